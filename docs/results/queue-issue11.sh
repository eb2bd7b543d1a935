#!/usr/bin/env bash
# The runs of issue 11 (the corrected mixture), in order, on commit be10bf6 checked out as a worktree at
# /work/runs/i11/code (`git worktree add /work/runs/i11/code be10bf6`); re-running it resumes: finished
# trials and runs are skipped, interrupted ones continue from their checkpoints.
# Issue 11 runs, one after another; re-running this script resumes where it stopped.
set -u
cd /work/runs/i11
export MUJOCO_GL=egl
# The code these runs use: a worktree of main at a fixed commit, so edits in /work/main do not reach them.
export PYTHONPATH=/work/runs/i11/code
hmp() { python -m hmp.cli "$@"; }
log() { echo "$(date -u +%FT%TZ) $*" >> driver.log; }
train() {  # train DIR ARGS...: start, or resume from the checkpoint(s)
  local dir=$1; shift
  if [ -f "$dir/checkpoint.msgpack" ] || [ -f "$dir/seed_0/checkpoint.msgpack" ]; then
    hmp train --resume "$dir" --no-progress >> "$dir.log" 2>&1
  else
    hmp train "$@" --out "$dir" --overwrite --no-progress >> "$dir.log" 2>&1
  fi
  log "$dir exit $?"
}
log "start at $(git -C /work/runs/i11/code rev-parse --short HEAD)"
while pgrep -f "out sweep-paper" > /dev/null; do sleep 30; done  # an earlier driver's sweep still running
hmp sweep nkcd --tasks dmc:cartpole-swingup --seeds 0,1,2 --steps 100000 --out sweep-paper --variants hmp-nkcd >> sweep-paper.log 2>&1; log "sweep-paper exit $?"
train hmp-nc-cartpole --env dmc:cartpole-swingup --preset hmp-nc --seed 0 --steps 100000
train mpo-cheetah-run --env dmc:cheetah-run --preset mpo --seeds 0-2 --steps 100000
hmp sweep nkcd --tasks dmc:cartpole-swingup --seeds 0,1,2 --steps 100000 --out sweep-ball --variants hmp-nkcd --set discrete_density=ball >> sweep-ball.log 2>&1; log "sweep-ball exit $?"
train hmp-nkcd-halfcheetah --env gym:HalfCheetah-v5 --preset hmp-nkcd --seed 0 --steps 100000
train mpo-halfcheetah --env gym:HalfCheetah-v5 --preset mpo --seed 0 --steps 100000
log "all done"
