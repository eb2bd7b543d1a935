#!/usr/bin/env bash
# Issue 13: the paper's Figures 3, 4 and 7 (row 1) at 3 seeds x 100k, and Figure 2's hmp-nc
# on cheetah-run (seed 0), DMC rows first, then
# Meta-World, then ANYmal. Every sweep resumes where it stopped: re-run this script
# (setsid nohup ./run.sh &). It needs the frozen code: git worktree add /work/runs/i13/code dccfde8.
# To stop: kill this script, then send one SIGINT to the `hmp.cli sweep` process (it checkpoints
# every trial and exits 130).
set -u
cd /work/runs/i13
export MUJOCO_GL=egl MENAGERIE_ROOT=/work/shared/menagerie
export PYTHONPATH=/work/runs/i13/code  # a worktree at a fixed commit: later edits do not reach the runs
hmp() { python -m hmp.cli "$@"; }
log() { echo "$(date -u +%FT%TZ) $*" >> driver.log; }
sweep() {  # sweep OUT EXPERIMENT TASKS... [--seeds S] -- VARIANTS...
  local out=$1 experiment=$2 seeds=0,1,2; shift 2
  local tasks=() variants=()
  while [ "$1" != "--" ]; do
    if [ "$1" = "--seeds" ]; then seeds=$2; shift 2; else tasks+=("$1"); shift; fi
  done; shift
  variants=("$@")
  # Two trials at once: 1.19x the throughput of one on this 2-core machine (benchmarks/parallel_trials.py).
  hmp sweep "$experiment" --tasks "${tasks[@]}" --seeds "$seeds" --steps 100000 --out "$out" \
      --variants "${variants[@]}" --parallel 2 >> "$out.log" 2>&1
  local rc=$?
  log "$out exit $rc"
  if [ $rc -eq 130 ]; then log "interrupted: stopping the queue"; exit 130; fi
}
log "start at $(git -C /work/runs/i13/code rev-parse --short HEAD)"
while pgrep -f "hmp.cli sweep" > /dev/null; do sleep 30; done  # a sweep left by an earlier driver first
sweep fig3-dmc        nc    dmc:cartpole-swingup -- hmp-nc gaussian-0.3 categorical-2
sweep fig4-dmc        nkcd  dmc:cheetah-run dmc:finger-spin -- hmp-nkcd rhpo ddpg
sweep fig4-components nkcd  dmc:cheetah-run -- gaussian kumaraswamy categorical discrete_gaussian
sweep fig2-cheetah    nc    dmc:cheetah-run --seeds 0 -- hmp-nc
sweep fig4-metaworld  nkcd  metaworld:push-v3 -- hmp-nkcd rhpo ddpg
sweep fig3-anymal     nc    anymal:walk -- hmp-nc gaussian-0.3 categorical-2
sweep fig4-anymal     nkcd  anymal:walk -- hmp-nkcd rhpo ddpg
sweep fig7-anymal     sigma anymal:run -- hmp sigma-0.3 sigma-3.0
log "all done"
