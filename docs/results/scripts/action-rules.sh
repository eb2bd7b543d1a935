#!/usr/bin/env bash
# Each finished run's return under the action rules mode, median, mean and sample of `hmp eval`
# (or those --rules names, e.g. "mode critic"), the same episodes for each (evaluation seed
# 12345). Prints a tab-separated table (run, rule, mean return over the episodes). The rule
# critic is also measured by critic-chosen-mode.py, which counts the steps on which the critic's
# pick differs from the selector's.
#
#   docs/results/scripts/action-rules.sh [--episodes 5] [--rules "mode median mean sample"] RUN_FOLDER...
set -eu
EPISODES=5
RULES="mode median mean sample"
while [ $# -gt 0 ]; do
  case $1 in
    --episodes) EPISODES=$2; shift 2 ;;
    --rules) RULES=$2; shift 2 ;;
    *) break ;;
  esac
done
export MUJOCO_GL=${MUJOCO_GL:-egl}
printf 'run\trule\treturn\n'
for run in "$@"; do
  for rule in $RULES; do
    line=$(python -m hmp.cli eval "$run" --episodes "$EPISODES" --seed 12345 --action "$rule" | grep ': return ')
    printf '%s\t%s\t%s\n' "$run" "$rule" "$(echo "$line" | sed 's/.*return \([-0-9.]*\).*/\1/')"
  done
done
