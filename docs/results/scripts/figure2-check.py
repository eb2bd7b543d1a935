"""Figure 2's division of labour, counted: in one deterministic cartpole-swingup episode of each
finished hmp-nc run, which component acts while the pole is swung up and which while it is held.

    python docs/results/scripts/figure2-check.py TASK_FOLDER [TASK_FOLDER ...]

TASK_FOLDER: a sweep's dmc-cartpole-swingup folder holding hmp-nc/seed_0.. with their saved
parameters (the committed records keep metrics, not parameters), such as
RUNS/cartpole-nc-critic-acts/dmc-cartpole-swingup of docs/results/scripts/credit.sh. Each run plays
one episode by its evaluation rule (the critic's pick by default) at `hmp eval`'s environment seed.
The pole counts as up from the first agent step at which cos(angle) (observation 1) exceeds 0.9;
before that step is the swing-up, after it the hold. Per run: the return, the step the pole first
comes up, the share of swing-up and hold steps each component acts on, the 5th-95th percentile of
each component's executed actions in each phase, and the share of the hold with the pole up.
Output: docs/results/figure2-check.txt.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from hmp.analysis.episode import record_episodes

UP = 0.9  # cos(angle) above which the pole counts as up


def spread(actions: np.ndarray) -> str:
    """The 5th-95th percentile of the executed actions, as the output prints it; "" for none."""
    return f" (actions {np.percentile(actions, 5):+.2f} to {np.percentile(actions, 95):+.2f})" if actions.size else ""


if len(sys.argv) < 2:
    sys.exit(__doc__)
for folder in sys.argv[1:]:
    for run in sorted((Path(folder) / "hmp-nc").glob("seed_*")):
        (episode,) = record_episodes(run)
        cos = episode.obs[:, 1]
        up_steps = np.flatnonzero(cos > UP)
        first_up = int(up_steps[0]) if up_steps.size else len(cos)
        swing, hold = episode.acted[:first_up], episode.acted[first_up:]
        print(f"{run}: return {episode.reward.sum():.1f} over {len(cos)} agent steps; pole up first at step {first_up}")
        for i, label in enumerate(episode.labels):
            line = f"  {label}: {np.mean(swing == i) if swing.size else 0:.2f} of the swing-up"
            line += spread(episode.action[:first_up][swing == i, 0])
            if hold.size:
                line += f", {np.mean(hold == i):.2f} of the hold" + spread(episode.action[first_up:][hold == i, 0])
            print(line)
        if hold.size:
            print(f"  pole up on {np.mean(cos[first_up:] > UP):.2f} of the hold")
