"""End to end: a short training run, the learner fitting its critic, the run folder, `hmp eval`."""

import csv
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import TINY, uniform_replay
from hmp.cli import main
from hmp.config import RunConfig
from hmp.envs import make_env
from hmp.learner import Learner
from hmp.networks import build_networks
from hmp.overrides import apply_overrides
from hmp.presets import preset


def learner_on_random_data(name: str, overrides: list[str], seed: int, transitions: int):
    """A learner of preset ``name`` at TINY sizes with ``overrides``, its initial state (key
    ``seed``), and a replay of ``transitions`` uniform-random cartpole steps with the numpy
    generator (seeded ``seed``) that filled it: (config, learner, state, replay, rng)."""
    cfg = apply_overrides(RunConfig(agent=preset(name)), TINY + overrides).agent
    env = make_env("dmc:cartpole-swingup", 0, 2)
    mixture, policy_net, critic_net = build_networks(cfg, env.spec.action_dim)
    learner = Learner(cfg, mixture, policy_net, critic_net)
    rng = np.random.default_rng(seed)
    replay = uniform_replay(env, transitions, cfg.critic.retrace_steps, rng)
    return cfg, learner, learner.init(jax.random.PRNGKey(seed), env.spec.obs_dim), replay, rng


def test_critic_loss_decreases_on_fixed_data():
    """With the targets frozen, repeated updates fit the Retrace targets: the critic loss falls."""
    cfg, learner, state, replay, rng = learner_on_random_data("hmp-nc", ["learner.target_update_period=100000"], 0, 600)
    step_fn = learner.make_step()
    batches = replay.sample(rng, cfg.learner.batch_size, cfg.learner.updates_per_call)
    losses = []
    for _ in range(60):
        state, metrics = step_fn(state, batches)
        losses.append(float(metrics.critic_loss))
    assert all(np.isfinite(losses))
    assert np.mean(losses[-10:]) < 0.5 * np.mean(losses[:10])


@pytest.mark.parametrize("behaviour", ["selector", "critic"])
@pytest.mark.parametrize("lag", [0, 1])
def test_actor_policy_is_the_target_a_call_began_with_or_ended_with(lag, behaviour):
    """learner.actor_lag: after a call the actor's parameters are the target policy at the call's
    start (1) or its end (0); with the target copied every update the two differ. Under behaviour
    "critic" the actor's critic is the target critic of the same moment; under "selector" the
    state holds none."""
    cfg, learner, state, replay, rng = learner_on_random_data(
        "hmp-nkcd",
        ["learner.target_update_period=1", f"learner.actor_lag={lag}", f"agent.behaviour={behaviour}"],
        1,
        300,
    )
    step_fn = learner.make_step()
    for _ in range(2):
        start = jax.tree.map(np.asarray, (state.target_policy, state.target_critic))
        state, _ = step_fn(state, replay.sample(rng, cfg.learner.batch_size, cfg.learner.updates_per_call))
        end = jax.tree.map(np.asarray, (state.target_policy, state.target_critic))
        want, other = (start, end) if lag else (end, start)
        actor = (state.actor_policy, state.actor_critic if behaviour == "critic" else want[1])
        jax.tree.map(np.testing.assert_array_equal, jax.tree.map(np.asarray, actor), want)
        for part, part_other in zip(want, other):
            assert any(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(part), jax.tree.leaves(part_other)))
        assert (state.actor_critic is None) == (behaviour == "selector")


def test_short_run_writes_run_folder_and_evaluates(tmp_path, capsys):
    run = tmp_path / "run"
    args = [
        "train",
        "--env",
        "dmc:cartpole-swingup",
        "--preset",
        "hmp-nkcd",
        "--steps",
        "3000",
        "--out",
        str(run),
        "--no-progress",
        "--set",
        "eval_every=1500",
        "--set",
        "eval_episodes=1",
    ]
    for item in TINY:
        args += ["--set", item]
    assert main(args) == 0
    for name in ("config.json", "metrics.csv", "learning_curve.png", "params.msgpack", "finished.json"):
        assert (run / name).is_file(), name
    rows = list(csv.DictReader(open(run / "metrics.csv")))
    assert [int(r["env_steps"]) for r in rows] == [0, 1500, 3000]
    assert json.loads((run / "finished.json").read_text()) == {"env_steps": 3000}
    last = rows[-1]
    for column in (
        "eval_return",
        "eval_return_sample",
        "critic_loss",
        "policy_loss",
        "temperature",
        "multiplier/selector",
        "multiplier/c0.mean",
        "kl/c1.a",
        "train_usage_3",
        "train_resp_3",
        "eval_usage_0",
    ):
        assert np.isfinite(float(last[column])), column
    assert int(last["updates"]) > 0
    # cartpole-swingup never terminates: 1000 env steps at action repeat 2 under both rules.
    assert float(last["eval_length"]) == float(last["eval_length_sample"]) == 500.0
    assert abs(sum(float(last[f"eval_usage_{i}"]) for i in range(4)) - 1.0) < 1e-6
    assert abs(sum(float(last[f"train_resp_{i}"]) for i in range(4)) - 1.0) < 1e-5

    for rule, words in (
        (None, "action rule critic: the mode of the component whose mode the critic values highest"),
        ("mode", "action rule mode: the mode of the most probable component"),
        ("mean", "action rule mean: the mixture's expected action"),
        ("sample", "action rule sample: a component drawn"),
    ):
        capsys.readouterr()
        assert main(["eval", str(run), "--episodes", "2"] + (["--action", rule] if rule else [])) == 0
        out = capsys.readouterr().out
        assert "over 2 episodes" in out and words in out and "component 3 (discrete_gaussian)" in out, out
        assert "episode lengths 500 500 (agent steps)" in out, out


@pytest.mark.parametrize(
    "args, message",
    [
        (["train", "--env", "dmc:cartpole-swingupp"], "did you mean dmc:cartpole-swingup"),
        (["train", "--env", "nosuch:thing"], "unknown environment"),
        (["train", "--preset", "nope"], "unknown preset"),
        (["train", "--set", "critic.no_such_field=1"], "unknown config key"),
        (["train", "--set", "seed=abc"], "expected an integer"),
        (["train", "--mixture", "categorical:n_bins=1"], "n_bins must be an integer >= 2"),
        (["train", "--mixture", "gaussian:sigma_ini=0"], "sigma_ini must be > 0"),
        (["train", "--mixture", "kumaraswamy:c_ini=-1"], "c_ini must be > 0"),
        (["train", "--mixture", "laplace"], "unknown head kind"),
        (["train", "--set", "components=[]"], "mixture is empty"),
        (["eval", "/nonexistent/run"], "not a run folder"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(args, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(args + (["--out", str(tmp_path / "run")] if args[0] == "train" else [])) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "run").exists() and not (tmp_path / "runs").exists()  # nothing half-written


def test_unconditional_selector_ignores_the_state_and_still_learns_its_logits():
    """selector.conditional=false: free logits, the same weights for every state; the M-step
    still trains them (they move away from uniform after a few updates on fixed data)."""
    cfg = apply_overrides(RunConfig(agent=preset("hmp-nc")), TINY + ["selector.conditional=false"]).agent
    mixture, policy_net, critic_net = build_networks(cfg, 1)
    learner = Learner(cfg, mixture, policy_net, critic_net)
    state = learner.init(jax.random.PRNGKey(1), 3)
    obs = jax.random.normal(jax.random.PRNGKey(2), (7, 3)) * 5.0
    weights = policy_net.apply(state.policy, obs)["selector"]
    np.testing.assert_allclose(weights, np.broadcast_to(weights[0], weights.shape), atol=1e-7)
    assert set(state.policy["params"]["selector"]) == {"logits"}

    rng = np.random.default_rng(0)
    T, B = cfg.critic.retrace_steps, cfg.learner.batch_size
    batch = {
        "obs": rng.normal(size=(1, T, B, 3)),
        "next_obs": rng.normal(size=(1, T, B, 3)),
        "action": rng.uniform(-1, 1, (1, T, B, 1)),
        "reward": rng.uniform(size=(1, T, B)),
        "discount": np.ones((1, T, B)),
        "end": np.zeros((1, T, B)),
        "behaviour_log_prob": np.zeros((1, T, B)),
    }
    batch = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), batch)
    step_fn = learner.make_step()
    before = np.asarray(state.policy["params"]["selector"]["logits"]).copy()
    for _ in range(5):
        state, metrics = step_fn(state, batch)
    assert np.isfinite(float(metrics.policy_loss))
    assert not np.allclose(np.asarray(state.policy["params"]["selector"]["logits"]), before)


def test_evaluation_seeds_come_from_their_own_stream():
    """An evaluation environment's seed is drawn above every run seed, so it is never any run's
    training seed; it is fixed per run seed and differs between run seeds."""
    from hmp.config import MAX_SEED
    from hmp.loop import evaluation_seed

    seeds = [0, 1, 2, 3, 10_000, 12345, MAX_SEED]
    drawn = [evaluation_seed(s) for s in seeds]
    assert all(MAX_SEED < d < 2**32 for d in drawn)
    assert len(set(drawn)) == len(seeds) and drawn == [evaluation_seed(s) for s in seeds]


def test_phase_timer_accounts_for_the_training_loop(tmp_path):
    """Every phase of the loop is timed, and the phases add up to no more than the whole run."""
    import time

    from hmp.loop import PhaseTimer, train_seed

    config = apply_overrides(
        RunConfig(env="dmc:cartpole-swingup", preset="mpo", steps=1200, agent=preset("mpo")),
        TINY + ["eval_every=600", "eval_episodes=1"],
    )
    timer = PhaseTimer()
    begin = time.perf_counter()
    train_seed(config, tmp_path / "run", progress=False, timer=timer)
    total = time.perf_counter() - begin
    phases = {"environment", "acting", "replay sampling", "learner", "evaluation", "checkpoint"}
    assert set(timer.seconds) == phases and all(timer.seconds[p] > 0 for p in phases)
    assert sum(timer.seconds.values()) < total


def test_actor_on_its_own_host_device_or_on_the_learners_gives_the_same_run(tmp_path):
    """HMP_HOST_DEVICES=1 (one CPU device: the actor shares the learner's) and the default (the
    actor on a second host device) train the same run: metrics equal, wall time apart."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    args = [
        "train",
        "--env",
        "dmc:cartpole-swingup",
        "--preset",
        "hmp-nc",
        "--steps",
        "1600",
        "--no-progress",
        "--set",
        "eval_every=800",
        "--set",
        "eval_episodes=1",
        "--set",
        "learner.target_update_period=2",
    ]
    args += [a for item in TINY for a in ("--set", item)]
    rows = {}
    for devices in ("1", "2"):
        run = tmp_path / f"devices-{devices}"
        env = dict(os.environ, HMP_HOST_DEVICES=devices)
        env.pop("XLA_FLAGS", None)
        code = (
            "import sys, jax, hmp.cli; n = len(jax.devices('cpu')); "
            f"assert n == {devices}, n; sys.exit(hmp.cli.main(sys.argv[1:]))"
        )
        subprocess.run(
            [sys.executable, "-c", code, *args, "--out", str(run)],
            check=True,
            env=env,
            cwd=Path(__file__).resolve().parents[1],
        )
        with open(run / "metrics.csv") as f:
            rows[devices] = [{k: v for k, v in row.items() if k != "wall_time_s"} for row in csv.DictReader(f)]
    assert len(rows["1"]) == 3 and rows["1"] == rows["2"]


def test_looped_under_vmap_gives_vmaps_values_one_call_per_seed():
    from hmp.learner import looped_under_vmap

    def fn(params, x):
        return jnp.tanh(x @ params["w"]) + params["b"]

    rng = np.random.default_rng(0)
    S, R, I, O = 3, 7, 4, 5
    params = {
        "w": jnp.asarray(rng.normal(size=(S, I, O)), jnp.float32),
        "b": jnp.asarray(rng.normal(size=O), jnp.float32),
    }
    x = jnp.asarray(rng.normal(size=(S, R, I)), jnp.float32)
    in_axes = ({"w": 0, "b": None}, 0)  # b is shared: not batched
    looped = jax.vmap(looped_under_vmap(fn), in_axes=in_axes)
    reference = np.tanh(np.einsum("sri,sio->sro", np.asarray(x, np.float64), np.asarray(params["w"], np.float64)))
    np.testing.assert_allclose(np.asarray(jax.jit(looped)(params, x)), reference + np.asarray(params["b"]), atol=1e-5)
    # The seeds loop (lax.map is a scan) over unbatched matmuls; plain vmap batches the matmul.
    jaxpr, plain = (str(jax.make_jaxpr(f)(params, x)) for f in (looped, jax.vmap(fn, in_axes=in_axes)))
    assert "scan" in jaxpr and "([], []))" in jaxpr
    assert "scan" not in plain and "([0], [0]))" in plain


@pytest.mark.parametrize(
    "name, overrides",
    [(name, ()) for name in ("mpo", "rhpo", "hmp-nc", "hmp-nkcd", "ddpg", "hmp-random:seed=1,k=5")]
    + [("hmp-nkcd", ("credit=mixture", "selector_target=samples")), ("hmp-nkcd", ("selector_target=samples",))],
)
def test_every_preset_trains(name, overrides):
    """A few learner calls of every preset (and of hmp-nkcd under Eq. 8's mixture credit, and with
    the selector scoring components over their samples): finite losses and state, every component's
    parameters (and a mixture's selector's) moved, responsibilities a distribution over the
    components."""
    cfg, learner, state, replay, rng = learner_on_random_data(name, list(overrides), 0, 300)
    step_fn = learner.make_step()
    before = jax.tree.map(np.asarray, state.policy)
    for _ in range(3):
        state, metrics = step_fn(state, replay.sample(rng, cfg.learner.batch_size, cfg.learner.updates_per_call))
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(state))
    assert np.isfinite(float(metrics.policy_loss)) and np.isfinite(float(metrics.critic_loss))
    for part, params in state.policy["params"].items():
        if part == "selector" and len(cfg.components) == 1:  # one component: log piH = 0 whatever the logit
            continue
        moved = max(
            float(np.abs(np.asarray(a) - b).max())
            for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(before["params"][part]))
        )
        assert moved > 0.0, part
    responsibility = np.asarray(metrics.responsibility)
    assert responsibility.shape == (len(cfg.components),) and abs(responsibility.sum() - 1.0) < 1e-5
