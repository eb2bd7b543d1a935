#!/usr/bin/env bash
# The learning check of a learner change: hmp-nkcd on cartpole-swingup, 3 seeds x 100k env steps,
# the same command as docs/results/cartpole-paper/ (results: docs/results/cartpole-speed-check/ at
# a3fe326, docs/results/cartpole-learner-check/ at 879cb87). Resumable: run it again and a trial
# cut short continues from its checkpoint.
#
#   RUNS=DIR CODE=WORKTREE docs/results/scripts/cartpole-speed-check.sh
#
# RUNS: the folder the sweep is written into (default runs/cartpole-speed-check). CODE: a worktree
# of the repository at the commit under test (git worktree add CODE a3fe326), so edits made while
# it runs do not reach the run (default: this checkout).
set -u
RUNS=${RUNS:-runs/cartpole-speed-check}
CODE=$(cd "${CODE:-$(dirname "$0")/../../..}" && pwd)
mkdir -p "$RUNS" && cd "$RUNS"
export MUJOCO_GL=${MUJOCO_GL:-egl} PYTHONPATH=$CODE
log() { echo "$(date -u +%FT%TZ) $*" >> driver.log; }
log "start at $(git -C "$CODE" rev-parse --short HEAD)"
python -m hmp.cli sweep nkcd --tasks dmc:cartpole-swingup --seeds 0,1,2 --steps 100000 --out sweep-paper \
    --variants hmp-nkcd >> sweep-paper.log 2>&1
log "sweep-paper exit $?"
