#!/usr/bin/env bash
# The single-task results of the agent at be10bf6, one run after another:
#   sweep-paper           hmp-nkcd on cartpole-swingup, 3 seeds        -> docs/results/cartpole-paper/
#   hmp-nc-cartpole       hmp-nc on cartpole-swingup, seed 0           -> docs/results/cartpole-nc-paper/
#   mpo-cheetah-run       mpo on cheetah-run, 3 seeds                  -> docs/results/cheetah-run-mpo/
#   sweep-ball            hmp-nkcd with discrete_density=ball, 3 seeds -> docs/results/cartpole-ball/
#   hmp-nkcd-halfcheetah, mpo-halfcheetah: gym:HalfCheetah-v5, seed 0  -> docs/results/halfcheetah-paper/
# 100k env steps each. Resumable: run it again and finished runs are skipped, a run cut short
# continues from its checkpoint.
#
#   RUNS=DIR CODE=WORKTREE docs/results/scripts/single-tasks.sh
#
# RUNS: the folder the runs are written into (default runs/single-tasks). CODE: a worktree of the
# repository at the commit under test (git worktree add CODE be10bf6), so edits made while it runs
# do not reach the runs (default: this checkout).
set -u
RUNS=${RUNS:-runs/single-tasks}
CODE=$(cd "${CODE:-$(dirname "$0")/../../..}" && pwd)
mkdir -p "$RUNS" && cd "$RUNS"
export MUJOCO_GL=${MUJOCO_GL:-egl} PYTHONPATH=$CODE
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
log "start at $(git -C "$CODE" rev-parse --short HEAD)"
hmp sweep nkcd --tasks dmc:cartpole-swingup --seeds 0,1,2 --steps 100000 --out sweep-paper --variants hmp-nkcd >> sweep-paper.log 2>&1; log "sweep-paper exit $?"
train hmp-nc-cartpole --env dmc:cartpole-swingup --preset hmp-nc --seed 0 --steps 100000
train mpo-cheetah-run --env dmc:cheetah-run --preset mpo --seeds 0-2 --steps 100000
hmp sweep nkcd --tasks dmc:cartpole-swingup --seeds 0,1,2 --steps 100000 --out sweep-ball --variants hmp-nkcd --set discrete_density=ball >> sweep-ball.log 2>&1; log "sweep-ball exit $?"
train hmp-nkcd-halfcheetah --env gym:HalfCheetah-v5 --preset hmp-nkcd --seed 0 --steps 100000
train mpo-halfcheetah --env gym:HalfCheetah-v5 --preset mpo --seed 0 --steps 100000
log "all done"
