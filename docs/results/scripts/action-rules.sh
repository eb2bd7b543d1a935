#!/usr/bin/env bash
# Each finished run's return under the action rules mode, median, mean and sample of `hmp eval`,
# the same episodes for each (evaluation seed 12345). Prints a tab-separated table (run, rule,
# mean return over the episodes). The rule critic: critic-chosen-mode.py, which also counts the
# steps on which the critic's pick differs from the selector's.
#
#   docs/results/scripts/action-rules.sh [--episodes 5] RUN_FOLDER...
set -eu
EPISODES=5
if [ "${1:-}" = "--episodes" ]; then EPISODES=$2; shift 2; fi
export MUJOCO_GL=${MUJOCO_GL:-egl}
printf 'run\trule\treturn\n'
for run in "$@"; do
  for rule in mode median mean sample; do
    line=$(python -m hmp.cli eval "$run" --episodes "$EPISODES" --seed 12345 --action "$rule" | grep ': return ')
    printf '%s\t%s\t%s\n' "$run" "$rule" "$(echo "$line" | sed 's/.*return \([-0-9.]*\).*/\1/')"
  done
done
