import os
from pathlib import Path

import pytest

# Tests never download: the ANYmal model comes from the offline Menagerie copy beside the repo.
os.environ.setdefault("MENAGERIE_ROOT", str(Path(__file__).resolve().parents[2] / "shared" / "menagerie"))
os.environ.setdefault("MUJOCO_GL", "egl")

# Small networks and batches, so end-to-end tests run in seconds on a 2-core CPU.
TINY = [
    "critic.layers=[32,32]",
    "selector.layers=[16]",
    "learner.batch_size=8",
    "mpo.num_samples=4",
    "learner.min_replay=200",
    "learner.updates_per_call=4",
]
# TINY for runs that learn, evaluate and checkpoint every 1000 env steps (action repeat 8), which
# the failure and run-guard tests stop, break and resume.
CHECKPOINTED = TINY + [
    "learner.min_replay=1000",
    "action_repeat=8",
    "eval_every=1000",
    "eval_episodes=1",
    "checkpoint_every=1000",
]


def one_error_line(capsys) -> str:
    """The one ``hmp: error:`` line a refused command printed on stderr (asserted: one line)."""
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("hmp: error: "), err
    return err


@pytest.fixture(scope="session", autouse=True)
def compile_cache(tmp_path_factory):
    """One persistent JAX compilation cache for the whole suite and the subprocesses it starts
    (through the environment they inherit), so that a learner compiled by one test is read back
    by the next that builds the same one (most use TINY on cartpole): only the first pays for
    compiling. Under pytest-xdist each worker has its own."""
    import jax
    from jax.experimental.compilation_cache import compilation_cache

    folder = tmp_path_factory.mktemp("jax-cache")
    previous = jax.config.jax_persistent_cache_min_compile_time_secs
    compilation_cache.set_cache_dir(str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    with pytest.MonkeyPatch.context() as environ:
        environ.setenv("JAX_COMPILATION_CACHE_DIR", str(folder))
        environ.setenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
        yield folder
    compilation_cache.reset_cache()
    jax.config.update("jax_compilation_cache_dir", None)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", previous)


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """A finished hmp-nkcd run on cartpole-swingup with TINY sizes (1200 env steps), shared by the
    tests that read a run folder's policy (load_policy, export, video)."""
    from hmp.cli import main

    folder = tmp_path_factory.mktemp("tiny") / "run"
    args = [
        "train",
        "--env",
        "dmc:cartpole-swingup",
        "--preset",
        "hmp-nkcd",
        "--steps",
        "1200",
        "--out",
        str(folder),
        "--no-progress",
        "--set",
        "eval_every=1200",
        "--set",
        "eval_episodes=1",
    ]
    assert main(args + [a for item in TINY for a in ("--set", item)]) == 0
    return folder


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
        replay.add(
            obs=obs,
            action=action,
            reward=step.reward,
            discount=1.0,
            end=float(step.truncated),
            next_obs=step.obs,
            behaviour_log_prob=math.log(0.5),
        )
        obs = env.reset() if step.truncated else step.obs
    return replay
