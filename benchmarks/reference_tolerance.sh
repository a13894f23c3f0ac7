#!/usr/bin/env bash
# How far the reference cases move under other CPU kernels, and under a change of the method: the
# measurement behind tests/test_reference_digest.py's RTOL. Prints, per case and condition, the
# largest relative deviation of progress.csv and of the weight summaries from a plain run here.
#   bash benchmarks/reference_tolerance.sh [smoke|ml1-3it ...]   (default: both; minutes each)
set -euo pipefail
cd "$(dirname "$0")/.."
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 MUJOCO_GL=${MUJOCO_GL:-egl}
PY=${PY:-.venv/bin/python}
T=tests/test_reference_digest.py
out=$(mktemp -d)
for case in "${@:-smoke ml1-3it}"; do
  for c in $case; do
    $PY $T summarise "$c" "$out/$c-base.json"
    # Other kernels, as another x86 CPU would pick them: torch's scalar (non-vectorised) ATen
    # kernels, then MKL limited to SSE4.2 and run in its conditional-numerical-reproducibility mode.
    ATEN_CPU_CAPABILITY=default $PY $T summarise "$c" "$out/$c-aten-default.json"
    MKL_ENABLE_INSTRUCTIONS=SSE4_2 MKL_CBWR=COMPATIBLE $PY $T summarise "$c" "$out/$c-mkl-sse42.json"
    # Method changes: one loss coefficient 10% off its default.
    $PY $T summarise "$c" "$out/$c-value-coef.json" --set ppo.value_coef=0.55
    $PY $T summarise "$c" "$out/$c-kl-weight.json" --set vae.kl_weight=0.11
    for cond in aten-default mkl-sse42 value-coef kl-weight; do
      echo "== $c: $cond against a plain run"
      $PY $T diff "$out/$c-$cond.json" "$out/$c-base.json"
    done
  done
done
