#!/usr/bin/env bash
# Issue 12 learning check: hmp-nkcd on cartpole-swingup, 3 seeds x 100k, the same command as
# docs/results/cartpole-paper (code be10bf6), on the sped-up code. Re-running resumes.
set -u
cd /work/runs/i12
export MUJOCO_GL=egl
export PYTHONPATH=/work/runs/i12/code  # a worktree at a fixed commit: later edits do not reach the run
hmp() { python -m hmp.cli "$@"; }
log() { echo "$(date -u +%FT%TZ) $*" >> driver.log; }
log "start at $(git -C /work/runs/i12/code rev-parse --short HEAD)"
hmp sweep nkcd --tasks dmc:cartpole-swingup --seeds 0,1,2 --steps 100000 --out sweep-paper --variants hmp-nkcd >> sweep-paper.log 2>&1; log "sweep-paper exit $?"
log "all done"
