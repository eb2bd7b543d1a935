#!/usr/bin/env bash
# The credit-assignment runs (docs/results/credit/): the guard against a component that cannot
# learn (also with the selector scored over the components' samples, the former default, and so
# with 20 E-step samples per component), Figure 7's learning-rate pair, hmp-nkcd and hmp-nc on
# cartpole-swingup by either selector target, hmp-nkcd under each credit assignment, with 20
# E-step samples per component (and MPO alone with hmp-nkcd's 5, and with 10), with the selector's
# mode target at a temperature of its own (on cheetah-run and cartpole-swingup), and on the other
# Figure 4 tasks, where each of its components alone follows (the Gaussian alone on finger-spin is
# the guard's mpo); hmp-nkcd on finger-spin and ANYmal walk again (-rerun), whose final
# parameters the evaluation rules are measured on; and, acting by the critic's pick (the default
# evaluation rule from 32484e6 on), hmp-nkcd on cartpole-swingup (seeds 0-5: -critic and -critic-s35)
# and cheetah-run, the guard beside a frozen Kumaraswamy and beside a frozen Categorical on
# cheetah-run, hmp-nc on cartpole-swingup (-critic), and the Gaussian alone (mpo) on cheetah-run
# at the same code, whose final parameters are kept to evaluate again (and both on seeds 3-5,
# -s35); and RHPO (four Gaussians) under component credit on cheetah-run, with 5 and with 20
# E-step samples per component; and hmp-nkcd on cheetah-run and cartpole-swingup and both guards
# on cheetah-run with the training episodes acting by the critic's pick of component
# (agent.behaviour=critic, the -critic-acts sweeps), and, with that the default (cbb4467 on), hmp-nc
# on cartpole-swingup, hmp-nkcd on finger-spin, ANYmal walk and Meta-World push, and both guards
# on finger-spin;
# 3 seeds (0-2 unless SEEDS= says) x 100k env steps per trial, two lanes
# side by side (one trial each at a time). Resumable: run it again and finished trials are skipped, a trial cut short resumes from
# its last checkpoint.
#
#   RUNS=DIR CODE=WORKTREE docs/results/scripts/credit.sh
#
# RUNS: the folder that holds the sweeps (default runs/credit). CODE: a worktree of the repository
# at the commit under test (git worktree add CODE COMMIT), so edits made while it runs do not reach
# the runs (default: this checkout). Stop: SIGINT each `hmp.cli sweep` (each trial checkpoints).
# ANYmal's row needs MuJoCo Menagerie: the anymal extra downloads it on first use; offline, export
# MENAGERIE_ROOT=<a local copy> before starting.
set -u
RUNS=${RUNS:-runs/credit}
CODE=$(cd "${CODE:-$(dirname "$0")/../../..}" && pwd)
mkdir -p "$RUNS" && cd "$RUNS"
export MUJOCO_GL=${MUJOCO_GL:-egl} OMP_NUM_THREADS=1 PYTHONPATH=$CODE
log() { echo "$(date -u +%FT%TZ) $*" >> driver.log; }
sweep() {  # sweep OUT EXPERIMENT TASK VARIANT...
  local out=$1 seeds=${SEEDS:-0-2} experiment=$2 task=$3; shift 3
  python -m hmp.cli sweep "$experiment" --tasks "$task" --seeds "$seeds" --steps 100000 --out "$out" \
      --variants "$@" --parallel 1 >> "$out.log" 2>&1
  log "$out $* exit $?"
}
# The former agent's Figure 4 rows beside the re-runs: hmp-nkcd (as hmp-nkcd-former), RHPO and
# DDPG on the four tasks, copied from the paper-figures study's runs (restore its record.json into
# RUNS first). Skipped when present.
former_figure4() {
  [ -d former-fig4 ] && return
  [ -d fig4-cheetah ] || { log "former-fig4 not made: restore paper-figures/record.json first"; return; }
  local sources="fig4-cheetah fig4-cheetah-ddpg fig4-finger fig4-metaworld fig4-anymal" sweep task variant
  for sweep in $sources; do
    for task in "$sweep"/*/; do
      for variant in hmp-nkcd rhpo ddpg; do
        [ -d "$task$variant" ] || continue
        mkdir -p "former-fig4/$(basename "$task")"
        cp -r "$task$variant" "former-fig4/$(basename "$task")/${variant/#hmp-nkcd/hmp-nkcd-former}"
      done
    done
  done
  python - $sources <<'PY'
import json, sys  # former-fig4's sweep.json: the copied sweeps' own, their tasks joined
sources = [json.load(open(f"{name}/sweep.json")) for name in sys.argv[1:]]
tasks = list(dict.fromkeys(task for s in sources for task in s["tasks"]))
folder = sources[0] | {"tasks": tasks, "variants": ["hmp-nkcd-former", "rhpo", "ddpg"]}
open("former-fig4/sweep.json", "w").write(json.dumps(folder, indent=1))
PY
  log "former-fig4 copied"
}
log "start at $(git -C "$CODE" rev-parse --short HEAD)"
former_figure4
{ sweep guard-cheetah guard dmc:cheetah-run guard-kumaraswamy-samples guard-categorical
  sweep guard-cheetah-mode guard dmc:cheetah-run guard-kumaraswamy
  sweep guard-cheetah-n40 guard dmc:cheetah-run guard-kumaraswamy-samples-n40
  sweep guard-finger guard dmc:finger-spin mpo guard-categorical
  sweep lr-cheetah learning_rates dmc:cheetah-run lr-pair lr-0.002
  sweep credit-cheetah credit dmc:cheetah-run hmp-nkcd-samples hmp-nkcd-mixture
  sweep credit-metaworld credit metaworld:push-v3 hmp-nkcd
  sweep components-finger nkcd dmc:finger-spin categorical kumaraswamy discrete_gaussian
  sweep components-metaworld nkcd metaworld:push-v3 categorical kumaraswamy gaussian discrete_gaussian
  sweep credit-cartpole-sel01 credit dmc:cartpole-swingup hmp-nkcd-sel01
  sweep credit-finger-rerun credit dmc:finger-spin hmp-nkcd
  sweep credit-cartpole-critic credit dmc:cartpole-swingup hmp-nkcd
  sweep cartpole-nc-critic nc dmc:cartpole-swingup hmp-nc
  sweep guard-cheetah-cat-critic guard dmc:cheetah-run guard-categorical
  sweep mpo-cheetah-critic guard dmc:cheetah-run mpo
  sweep credit-cheetah-rhpo credit dmc:cheetah-run rhpo
  SEEDS=3-5 sweep credit-cheetah-critic-s35 credit dmc:cheetah-run hmp-nkcd
  sweep credit-cheetah-critic-acts credit dmc:cheetah-run hmp-nkcd-critic-acts
  sweep guard-cheetah-critic-acts guard dmc:cheetah-run guard-kumaraswamy-critic-acts
  sweep cartpole-nc-critic-acts nc dmc:cartpole-swingup hmp-nc
  sweep credit-finger-critic-acts credit dmc:finger-spin hmp-nkcd
  sweep guard-finger-critic-acts guard dmc:finger-spin guard-kumaraswamy; } &
{ sweep guard-finger-mode guard dmc:finger-spin guard-kumaraswamy
  sweep cartpole credit dmc:cartpole-swingup hmp-nkcd-samples
  sweep cartpole-mode credit dmc:cartpole-swingup hmp-nkcd
  sweep cartpole-nc nc dmc:cartpole-swingup hmp-nc-samples
  sweep cartpole-nc-mode nc dmc:cartpole-swingup hmp-nc
  sweep credit-cheetah-mode credit dmc:cheetah-run hmp-nkcd
  sweep credit-finger credit dmc:finger-spin hmp-nkcd
  sweep credit-cheetah-n5 credit dmc:cheetah-run mpo-n5
  sweep credit-cheetah-n10 credit dmc:cheetah-run mpo-n10
  sweep lr-cheetah-slow learning_rates dmc:cheetah-run lr-2e-05
  sweep credit-anymal credit anymal:walk hmp-nkcd
  sweep credit-cheetah-n80 credit dmc:cheetah-run hmp-nkcd-n80
  sweep components-anymal nkcd anymal:walk categorical kumaraswamy gaussian discrete_gaussian
  sweep credit-cheetah-sel01 credit dmc:cheetah-run hmp-nkcd-sel01
  sweep credit-anymal-rerun credit anymal:walk hmp-nkcd
  sweep credit-cheetah-critic credit dmc:cheetah-run hmp-nkcd
  sweep guard-cheetah-critic guard dmc:cheetah-run guard-kumaraswamy
  SEEDS=3-5 sweep credit-cartpole-critic-s35 credit dmc:cartpole-swingup hmp-nkcd
  sweep credit-cheetah-rhpo-n80 credit dmc:cheetah-run rhpo-n80
  SEEDS=3-5 sweep mpo-cheetah-critic-s35 guard dmc:cheetah-run mpo
  sweep credit-cartpole-critic-acts credit dmc:cartpole-swingup hmp-nkcd-critic-acts
  sweep guard-cheetah-cat-critic-acts guard dmc:cheetah-run guard-categorical-critic-acts
  sweep credit-anymal-critic-acts credit anymal:walk hmp-nkcd
  sweep credit-metaworld-critic-acts credit metaworld:push-v3 hmp-nkcd
  sweep guard-finger-cat-critic-acts guard dmc:finger-spin guard-categorical; } &
wait
log "all done"
