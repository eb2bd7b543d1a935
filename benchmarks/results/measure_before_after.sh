#!/usr/bin/env bash
# The learner's speed before and after a change (docs/BENCHMARKS.md, "Learner and end to end"):
# learner_speed.py on both checkouts (hmp-nkcd and mpo, 1 and 8 seeds), two more end-to-end repeats
# of each, side_by_side.py against sbx SAC and the paper profile on this checkout.
#
#   BEFORE=WORKTREE [OUT=DIR] [BENCH_PYTHON=PYTHON] benchmarks/results/measure_before_after.sh
#
# BEFORE: a worktree of the code to compare against. OUT: where the JSON and logs go (default
# runs/bench). BENCH_PYTHON: a python with the bench extra (default python). Training and sweep
# processes on the machine are paused (SIGSTOP) while it runs and continued at its end.
set -u
cd "$(dirname "$0")/../.."
out=${OUT:-runs/bench}
mkdir -p "$out"
pids=$(pgrep -f "hmp.cli train|hmp.cli sweep" | tr '\n' ' ')
[ -n "$pids" ] && kill -STOP $pids
trap '[ -n "$pids" ] && kill -CONT $pids' EXIT
export MUJOCO_GL=egl
echo "$(date -u +%T) start; paused: $pids" > $out/measure.log
PYTHONPATH=${BEFORE:?a worktree of the code to compare against} python benchmarks/learner_speed.py --presets hmp-nkcd mpo --seeds 1 8 --json $out/before.json > $out/before.txt 2>&1
echo "$(date -u +%T) before done" >> $out/measure.log
PYTHONPATH=. python benchmarks/learner_speed.py --presets hmp-nkcd mpo --seeds 1 8 --json $out/after.json > $out/after.txt 2>&1
echo "$(date -u +%T) after done" >> $out/measure.log
for r in 1 2; do
  PYTHONPATH=${BEFORE:?a worktree of the code to compare against} python benchmarks/learner_speed.py --presets hmp-nkcd --seeds --json $out/ab_before_$r.json > $out/ab_before_$r.txt 2>&1
  PYTHONPATH=. python benchmarks/learner_speed.py --presets hmp-nkcd --seeds --json $out/ab_after_$r.json > $out/ab_after_$r.txt 2>&1
done
echo "$(date -u +%T) ab done" >> $out/measure.log
${BENCH_PYTHON:-python} benchmarks/side_by_side.py --steps 20000 --rounds 2 --json $out/side_by_side.json > $out/side_by_side.txt 2>&1
echo "$(date -u +%T) side by side done" >> $out/measure.log
PYTHONPATH=. python benchmarks/learner_speed.py --presets hmp-nkcd --set profile=paper --calls 2 --train-steps 0 --seeds --json $out/paper_profile_cpu.json > $out/paper_profile_cpu.txt 2>&1
echo "$(date -u +%T) all done" >> $out/measure.log
