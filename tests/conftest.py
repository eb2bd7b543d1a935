import os
from pathlib import Path

# Tests never download: the ANYmal model comes from the offline Menagerie copy beside the repo.
os.environ.setdefault("MENAGERIE_ROOT", str(Path(__file__).resolve().parents[2] / "shared" / "menagerie"))
os.environ.setdefault("MUJOCO_GL", "egl")

# Small networks and batches, so end-to-end tests run in seconds on a 2-core CPU.
TINY = ["critic.layers=[32,32]", "selector.layers=[16]", "learner.batch_size=8", "mpo.num_samples=4",
        "learner.min_replay=200", "learner.updates_per_call=4"]


def uniform_replay(env, transitions: int, sequence_length: int, rng):
    """A SequenceReplay of ``transitions`` steps of ``env`` under uniform random actions
    (behaviour density 1/2 per dimension on [-1, 1]: a 1-d action's log-density log 0.5)."""
    import math

    from hmp.replay import SequenceReplay
    replay = SequenceReplay(transitions, env.spec.obs_dim, env.spec.action_dim, sequence_length)
    obs = env.reset()
    for _ in range(transitions):
        action = rng.uniform(-1, 1, env.spec.action_dim)
        step = env.step(action)
        replay.add(obs=obs, action=action, reward=step.reward, discount=1.0, end=float(step.truncated),
                   next_obs=step.obs, behaviour_log_prob=math.log(0.5))
        obs = env.reset() if step.truncated else step.obs
    return replay
