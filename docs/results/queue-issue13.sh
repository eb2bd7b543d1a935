#!/usr/bin/env bash
# Issue 13: the paper's Figures 3, 4 and 7 (row 1) at 3 seeds x 100k, and Figure 2's hmp-nc on
# cheetah-run (seed 0). Two lanes of sweeps run side by side, one trial each at a time (two trials
# at once: 1.19x the throughput of one on the 2-core CPU VM, benchmarks/parallel_trials.py), and no
# lane waits for the other's sweep to end. DMC and Meta-World rows first (all done by session 7),
# ANYmal last: 2.9 hours a trial beside another, more than a session has left, so each ANYmal trial
# may start until 10 minutes before END and is then stopped by SIGINT, checkpointing the episodes
# under way (format 4), to resume in the next session.
#
# Start (or continue):  cd /work/runs/i13 && setsid nohup ./run.sh > /dev/null 2>&1 &
#   It needs frozen code, a worktree at a fixed commit: git worktree add /work/runs/i13/code COMMIT
#   (session 4 ran 71fb2ef, session 5 14c179b; later sessions need a commit that has `hmp restore`,
#   2026-12-17 or later). The committed record of finished runs (docs/results/paper-figures/
#   record.json, written by `hmp report docs/results/paper-figures.toml`) is restored into this
#   folder first (`hmp restore`, which keeps runs already here), so its trials are skipped; a
#   trial cut short resumes from its checkpoint where this machine still has it, else restarts.
# One lane:  LANES=1 ./run.sh runs lane B's sweeps, then lane A's, one trial at a time: an ANYmal
#   trial alone takes 1.6 hours and so finishes within a session, where two side by side (2.9
#   hours each) would both be cut short; for a machine that does not keep /work/runs (session 8's).
# Stop:  pkill -f "bash ./run.sh"; then one SIGINT to each `hmp.cli sweep` process (every trial
#   checkpoints and the sweep exits 130).
# A machine with an end time: END=2026-12-19T04:00Z ./run.sh gives each sweep --start-before END less
#   its trial's expected time beside another (--minutes, 65 by default for a 3-seed DMC trial, 85
#   for Meta-World, 25 for one seed; 10 for ANYmal, which resumes mid-episode): a DMC trial starts
#   only where it can finish, so a short trial still starts where a long one cannot. Trials left
#   (exit 75) wait for the next start. The driver does not stop anything at END: send the SIGINTs.
set -u
cd /work/runs/i13
export MUJOCO_GL=egl MENAGERIE_ROOT=/work/shared/menagerie
export OMP_NUM_THREADS=1  # one core's pools per trial process: two lanes share the two cores
export PYTHONPATH=/work/runs/i13/code  # a worktree at a fixed commit: later edits do not reach the runs
hmp() { python -m hmp.cli "$@"; }
log() { echo "$(date -u +%FT%TZ) $*" >> driver.log; }
sweep() {  # sweep OUT EXPERIMENT TASKS... [--seeds S] [--minutes M] -- VARIANTS...
  local out=$1 experiment=$2 seeds=0,1,2 minutes=65; shift 2
  local tasks=() variants=() guard=()
  while [ "$1" != "--" ]; do
    case "$1" in
      --seeds) seeds=$2; shift 2 ;;
      --minutes) minutes=$2; shift 2 ;;
      *) tasks+=("$1"); shift ;;
    esac
  done; shift
  variants=("$@")
  if [ -n "${END:-}" ]; then guard=(--start-before "$(date -u -d "$END - $minutes minutes" +%FT%TZ)"); fi
  hmp sweep "$experiment" --tasks "${tasks[@]}" --seeds "$seeds" --steps 100000 --out "$out" \
      --variants "${variants[@]}" --parallel 1 "${guard[@]}" >> "$out.log" 2>&1
  local rc=$?
  log "$out exit $rc"
  if [ $rc -eq 130 ]; then log "interrupted: stopping lane"; exit 130; fi
}
lane_a() {
sweep fig4-finger     nkcd  dmc:finger-spin -- hmp-nkcd rhpo ddpg
sweep fig4-metaworld  nkcd  metaworld:push-v3 --minutes 85 -- hmp-nkcd rhpo ddpg
sweep fig3-dmc        nc    dmc:cartpole-swingup -- hmp-nc gaussian-0.3 categorical-2
sweep fig3-anymal     nc    anymal:walk --minutes 10 -- hmp-nc gaussian-0.3 categorical-2
}
lane_b() {
sweep fig4-cheetah-ddpg nkcd dmc:cheetah-run -- ddpg
sweep fig4-components nkcd  dmc:cheetah-run -- gaussian kumaraswamy categorical discrete_gaussian
sweep fig2-cheetah    nc    dmc:cheetah-run --seeds 0 --minutes 25 -- hmp-nc
sweep fig4-cheetah    nkcd  dmc:cheetah-run -- hmp-nkcd rhpo
sweep fig4-anymal     nkcd  anymal:walk --minutes 10 -- hmp-nkcd rhpo ddpg
sweep fig7-anymal     sigma anymal:run --minutes 10 -- hmp sigma-0.3 sigma-3.0
}
log "start at $(git -C /work/runs/i13/code rev-parse --short HEAD)"
record=/work/main/docs/results/paper-figures/record.json
if [ -f "$record" ]; then hmp restore "$record" . >> driver.log 2>&1 || exit 2; fi
while pgrep -f "hmp.cli sweep" > /dev/null; do sleep 30; done  # sweeps left by an earlier driver first
if [ "${LANES:-2}" = 1 ]; then lane_b; lane_a; else lane_a & lane_b & wait; fi
log "all done"
