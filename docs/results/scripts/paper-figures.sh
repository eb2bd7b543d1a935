#!/usr/bin/env bash
# The study of the paper's figures (docs/results/paper-figures.toml): Figures 3, 4 and 7 (row 1)
# at 3 seeds x 100k env steps per trial, and Figure 2's hmp-nc on cheetah-run (seed 0). Two lanes
# of sweeps run side by side, one trial each at a time, and neither lane waits for the other's
# sweep to end (two trials at once give 1.19x the throughput of one on a 2-core CPU,
# benchmarks/parallel_trials.py). Resumable: run it again and finished trials are skipped, a trial
# cut short resumes from its last checkpoint (on ANYmal, mid-episode).
#
#   RUNS=DIR CODE=WORKTREE [LANES=1] [END=TIME] docs/results/scripts/paper-figures.sh
#
# RUNS: the folder that holds the sweeps (default runs/paper-figures, which the study file reads).
#   The committed record of finished runs (docs/results/paper-figures/record.json) is restored
#   into it first (`hmp restore`, which keeps runs already there), so the trials it records are
#   skipped.
# CODE: a worktree of the repository at the commit under test (git worktree add CODE COMMIT), so
#   edits made while it runs do not reach the runs (default: this checkout).
# LANES=1: lane B's sweeps, then lane A's, one trial at a time (an ANYmal trial alone takes about
#   1.6 hours on 2 cores, two side by side about 2.9 hours each).
# END: a time after which no trial should be running (a machine lent until then). Each sweep gets
#   --start-before END less its trial's expected time beside another (--minutes: 65 for a 3-seed
#   DMC trial by default, 85 for Meta-World, 25 for one seed, 10 for ANYmal, which resumes
#   mid-episode), so a trial starts only where it can finish. Trials left (exit 75) wait for the
#   next start. The driver stops nothing at END.
# ANYmal needs the anymal extra (pip install -e ".[anymal]"), or MENAGERIE_ROOT set to a local
#   copy of MuJoCo Menagerie.
# Stop: SIGINT each `hmp.cli sweep` process; every trial checkpoints, the sweep exits 130 and its
#   lane stops.
set -u
RUNS=${RUNS:-runs/paper-figures}
CODE=$(cd "${CODE:-$(dirname "$0")/../../..}" && pwd)
record=$(cd "$(dirname "$0")/.." && pwd)/paper-figures/record.json
mkdir -p "$RUNS" && cd "$RUNS"
export MUJOCO_GL=${MUJOCO_GL:-egl}
export OMP_NUM_THREADS=1  # one core's pools per trial process: two lanes share two cores
export PYTHONPATH=$CODE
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
log "start at $(git -C "$CODE" rev-parse --short HEAD)"
if [ -f "$record" ]; then hmp restore "$record" . >> driver.log 2>&1 || exit 2; fi
if [ "${LANES:-2}" = 1 ]; then lane_b; lane_a; else lane_a & lane_b & wait; fi
log "all done"
