#!/usr/bin/env bash
# How much one run's mean-action success moves between its own consecutive checkpoints.
#
#   benchmarks/checkpoint_swing.sh runs/SRC NAME [STEPS_PER_CHECKPOINT] [CHECKPOINTS]
#
# Copies runs/SRC to runs/NAME (the source is left as it is), continues the copy with --resume
# STEPS_PER_CHECKPOINT (default 25000) env steps at a time, CHECKPOINTS (default 4) times, and
# after each prints the mean-action train success (rollout 1 / 2 / max, 50 goals) of the new
# checkpoint. An ML1 run; about 1-2 min per checkpoint on 2 cores.
set -euo pipefail
src=$1
dst=runs/$2
every=${3:-25000}
count=${4:-4}
cfohlr=$(dirname "$0")/../.venv/bin/cfohlr
python=$(dirname "$0")/../.venv/bin/python
[ -e "$dst" ] && { echo "$dst exists: choose another NAME" >&2; exit 2; }
cp -r "$src" "$dst"
start=$("$python" -c "import json, sys; print(json.load(open(sys.argv[1]))['env_steps'])" \
        "$dst/checkpoint/meta.json")
for k in $(seq 1 "$count"); do
    n=$((start + k * every))
    "$cfohlr" train --out "$dst" --resume --train.total-env-steps "$n" --launch.update-threads 1 \
        --quiet > /dev/null 2>&1
    echo "$dst at $n env steps: $("$cfohlr" evaluate "$dst" --split train --goals 50 --no-write \
        --quiet --n-workers 0 2>&1 | grep 'train mean')"
done
