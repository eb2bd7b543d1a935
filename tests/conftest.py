import os
from pathlib import Path

# Tests never download: the ANYmal model comes from the offline Menagerie copy beside the repo.
os.environ.setdefault("MENAGERIE_ROOT", str(Path(__file__).resolve().parents[2] / "shared" / "menagerie"))
os.environ.setdefault("MUJOCO_GL", "egl")

# Small networks and batches, so end-to-end tests run in seconds on a 2-core CPU.
TINY = ["critic.layers=[32,32]", "selector.layers=[16]", "learner.batch_size=8", "mpo.num_samples=4",
        "learner.min_replay=200", "learner.updates_per_call=4"]
