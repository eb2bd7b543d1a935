#!/usr/bin/env bash
# What each component of a finished mixture learned inside it: `hmp eval RUN --component I` for
# every seed folder and component of the trials given, acting by each component's mode alone, and
# by the mode of the mixture's most probable component for comparison (whatever rule the run was
# evaluated by in training). Prints a tab-separated table (trial, seed, who acted,
# mean return over the episodes).
#
#   docs/results/scripts/component-returns.sh [--episodes 5] TRIAL_FOLDER...
#
# TRIAL_FOLDER: a trial of a sweep (its seed_<s> folders hold finished runs), e.g.
# runs/credit/credit-cheetah/dmc-cheetah-run/hmp-nkcd.
set -eu
EPISODES=5
if [ "${1:-}" = "--episodes" ]; then EPISODES=$2; shift 2; fi
export MUJOCO_GL=${MUJOCO_GL:-egl}
printf 'trial\tseed\tacting\treturn\n'
for trial in "$@"; do
  for run in "$trial"/seed_*; do
    seed=${run##*seed_}
    m=$(python -c "import json,sys; print(len(json.load(open(sys.argv[1]))['run']['agent']['components']))" "$run/config.json")
    line=$(python -m hmp.cli eval "$run" --episodes "$EPISODES" --action mode | grep ': return ')
    printf '%s\t%s\t%s\t%s\n' "$trial" "$seed" "mixture (mode of the most probable)" "$(echo "$line" | sed 's/.*return \([-0-9.]*\).*/\1/')"
    for ((i = 0; i < m; i++)); do
      line=$(python -m hmp.cli eval "$run" --episodes "$EPISODES" --component "$i" | grep ': return ')
      who=$(echo "$line" | sed 's/.*(component \([0-9]*\) (\([a-z_]*\)).*/\1 \2/')
      printf '%s\t%s\t%s\t%s\n' "$trial" "$seed" "component $who alone" "$(echo "$line" | sed 's/.*return \([-0-9.]*\).*/\1/')"
    done
  done
done
