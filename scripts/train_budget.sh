#!/usr/bin/env bash
# Train a set of variants/seeds to one env-step budget, LANES runs at a time (issue 7's
# equal-budget comparison). Rerun the same command to continue after a stop: each run resumes
# from its last checkpoint, and a run already at the budget returns at once.
#
#   nohup scripts/train_budget.sh > runs/budget.log 2>&1 &
#   BUDGET=4000000 scripts/train_budget.sh          # raise the budget of every run later
#
# Environment: PRESET (ml10), BUDGET (2000000 env steps), RUNS ("variant:seed ..."),
# LANES (2 parallel runs; each uses one torch thread for its updates), EXTRA (more
# `cfohlr train` arguments for new runs), RUNS_DIR (runs), SHIP_TO (a folder: ship each run
# that reached the budget into SHIP_TO/NAME, evaluated on both splits with SHIP_GOALS (40) goals per class;
# where run folders do not outlive a session, the shipped copy is what can be committed).
set -u
PRESET=${PRESET:-ml10}
BUDGET=${BUDGET:-2000000}
RUNS=${RUNS:-"cfohlr:0 no_hlc:0 cfohlr:1 no_hlc:1 no_c2f:0 varibad:0 varibad:1"}
LANES=${LANES:-2}
EXTRA=${EXTRA:-}
SHIP_GOALS=${SHIP_GOALS:-40}
RUNS_DIR=${RUNS_DIR:-runs}
CFOHLR=${CFOHLR:-$(dirname "$0")/../.venv/bin/cfohlr}
mkdir -p "$RUNS_DIR"

train_one() {  # variant seed
    local out="$RUNS_DIR/$PRESET-$1-s$2"
    local common=(--train.total-env-steps "$BUDGET" --launch.update-threads 1 --quiet)
    if [ -f "$out/checkpoint/config.json" ]; then
        echo "$(date -u +%FT%TZ) resume $out to $BUDGET steps"
        "$CFOHLR" train --out "$out" --resume "${common[@]}" >> "$out.log" 2>&1
    else
        echo "$(date -u +%FT%TZ) start $out ($BUDGET steps) $EXTRA"
        # shellcheck disable=SC2086
        "$CFOHLR" train --preset "$PRESET" --variant "$1" --seed "$2" --out "$out" \
            "${common[@]}" $EXTRA >> "$out.log" 2>&1
    fi
    local status=$?
    echo "$(date -u +%FT%TZ) $out exited with $status"
    if [ "$status" -eq 0 ] && [ -n "${SHIP_TO:-}" ]; then
        "$CFOHLR" ship "$out" --out "$SHIP_TO/$(basename "$out")" --split both --goals "$SHIP_GOALS" --quiet \
            >> "$out.log" 2>&1
        echo "$(date -u +%FT%TZ) $out shipped to $SHIP_TO with $?"
    fi
}

lane() {  # lane index: every LANES-th run of RUNS, one after another
    local i=0
    for run in $RUNS; do
        if [ $((i % LANES)) -eq "$1" ]; then
            train_one "${run%%:*}" "${run##*:}"
        fi
        i=$((i + 1))
    done
}

stop() {  # SIGTERM the runs of our lanes only (each saves its checkpoint), then the lanes
    trap - INT TERM
    for pid in "${lanes[@]}"; do
        pkill -TERM -P "$pid" 2>/dev/null
        kill -TERM "$pid" 2>/dev/null
    done
    wait
    exit 143
}
lanes=()
for l in $(seq 0 $((LANES - 1))); do
    lane "$l" &
    lanes+=("$!")
done
trap stop INT TERM
wait
