"""A policy to take away: hmp.load_policy (numpy in, numpy out) and hmp export, run by a script
that cannot import hmp."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import hmp
from hmp import run_dir
from hmp.cli import main
from hmp.envs import make_env
from hmp.networks import build_networks

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "run_exported_policy.py"


def observations(n: int, seed: int = 0) -> np.ndarray:
    env = make_env("dmc:cartpole-swingup", seed)
    obs = [env.reset()]
    for _ in range(n - 1):
        obs.append(env.step(np.random.default_rng(len(obs)).uniform(-1, 1, 1)).obs)
    return np.stack(obs)


def test_load_policy_acts_by_the_mode_of_the_most_probable_component(tiny_run):
    run = tiny_run
    policy = hmp.load_policy(run, action="mode")
    obs = observations(16)
    actions = policy(obs)
    assert actions.shape == (16, 1) and actions.dtype == np.float32 and policy.rule == "mode"
    # Independently: the saved parameters through the networks, the argmax component's mode.
    config = run_dir.read_config(run).config
    mixture, policy_net, _ = build_networks(config.agent, 1)
    dist = policy_net.apply(run_dir.load_params(run)["policy"], obs)
    top = np.argmax(np.asarray(dist["selector"]), -1)
    modes = np.stack([np.asarray(h.mode(p)) for h, p in zip(mixture.heads, dist["components"])], 1)
    # float32: the Kumaraswamy's mode ((a - 1) / (ab - 1))^(1/a) jitted and fused against eager
    # differs by a few 1e-6 where that head is the most probable.
    np.testing.assert_allclose(actions, modes[np.arange(16), top], atol=2e-5)
    np.testing.assert_allclose(policy(obs[3]), actions[3], atol=2e-5)  # one observation, no batch axis
    mean = hmp.load_policy(run, action="mean")(obs)
    assert np.all(np.abs(mean) <= 1.0) and not np.allclose(mean, actions)


def test_load_policy_by_the_critic_rule_and_its_export(tiny_run, tmp_path, capsys):
    """The default rule, "critic": the mode of the component whose mode the run's saved critic
    values highest, computed here from the saved parameters through the networks; `hmp export`
    bakes the critic in and acts the same without hmp; `hmp eval --action critic --component 0`
    is refused in one line."""
    run = tiny_run
    policy = hmp.load_policy(run)
    obs = observations(16)
    actions = policy(obs)
    config = run_dir.read_config(run).config
    mixture, policy_net, critic_net = build_networks(config.agent, 1)
    saved = run_dir.load_params(run)
    dist = policy_net.apply(saved["policy"], obs)
    modes = np.stack([np.asarray(h.mode(p)) for h, p in zip(mixture.heads, dist["components"])], 1)  # [B, M, 1]
    q = np.stack(
        [np.asarray(critic_net.apply(saved["critic"], obs, modes[:, i])) for i in range(len(mixture.heads))], 1
    )
    np.testing.assert_allclose(actions, modes[np.arange(16), np.argmax(q, 1)], atol=1e-6)
    assert policy.rule == "critic"
    out = tmp_path / "policy.jaxexport"
    assert main(["export", str(run), "--out", str(out)]) == 0
    assert "rule critic" in capsys.readouterr().out
    np.save(tmp_path / "obs.npy", obs)
    assert run_example(tmp_path, out, tmp_path / "obs.npy", tmp_path / "act.npy").returncode == 0
    np.testing.assert_allclose(np.load(tmp_path / "act.npy"), actions, atol=1e-6)
    assert main(["eval", str(run), "--episodes", "1", "--action", "critic", "--component", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--action critic lets the critic choose the component" in err[0], err


def test_sample_is_seeded_and_random(tiny_run):
    run = tiny_run
    policy = hmp.load_policy(run)
    obs = observations(4)
    np.testing.assert_array_equal(policy.sample(obs, 3), policy.sample(obs, 3))
    draws = np.stack([policy.sample(obs, np.random.default_rng(s)) for s in range(20)])
    assert len({tuple(d.ravel()) for d in draws}) > 15


def test_load_policy_drives_an_episode_in_plain_python(tiny_run):
    run = tiny_run
    policy, env = hmp.load_policy(run), make_env("dmc:cartpole-swingup", seed=5, action_repeat=2)
    obs, done, total, steps = env.reset(), False, 0.0, 0
    while not done:
        step = env.step(policy(obs))
        obs, total, steps, done = step.obs, total + step.reward, steps + 1, step.terminated or step.truncated
    assert steps == 500 and np.isfinite(total)


def test_bad_policy_inputs(tiny_run, tmp_path):
    run = tiny_run
    with pytest.raises(ValueError, match="shape"):
        hmp.load_policy(run)(np.zeros(3))
    with pytest.raises(ValueError, match="must be one of mode, median, mean, critic"):
        hmp.load_policy(run, action="sample")
    (tmp_path / "unfinished").mkdir()
    run_dir.atomic_write(tmp_path / "unfinished" / run_dir.CONFIG, (run / run_dir.CONFIG).read_bytes())
    with pytest.raises(ValueError, match="no saved parameters"):
        hmp.load_policy(tmp_path / "unfinished")
    assert main(["export", str(tmp_path / "unfinished"), "--out", str(tmp_path / "p.jaxexport")]) == 2


def test_exported_policy_runs_without_hmp(tiny_run, tmp_path, capsys):
    run = tiny_run
    out = tmp_path / "policy.jaxexport"
    assert main(["export", str(run), "--out", str(out)]) == 0
    assert "rule critic" in capsys.readouterr().out
    obs = observations(7, seed=2)
    np.save(tmp_path / "obs.npy", obs)
    # The example script, in a process where importing hmp fails.
    code = (
        f"import sys; sys.modules['hmp'] = None; "
        f"sys.argv = ['run', {str(out)!r}, {str(tmp_path / 'obs.npy')!r}, {str(tmp_path / 'act.npy')!r}]; "
        f"exec(open({str(EXAMPLE)!r}).read())"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=tmp_path)
    np.testing.assert_allclose(np.load(tmp_path / "act.npy"), hmp.load_policy(run)(obs), atol=1e-6)
    # A changed byte is caught by the checksum.
    data = bytearray(out.read_bytes())
    data[len(data) // 2] ^= 0xFF
    out.write_bytes(bytes(data))
    failed = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path)
    assert failed.returncode != 0 and "does not match the checksum" in failed.stderr


def run_example(tmp_path, *args) -> subprocess.CompletedProcess:
    """examples/run_exported_policy.py with ``args``, in a process where importing hmp fails."""
    code = (
        f"import sys; sys.modules['hmp'] = None; sys.argv = ['run', *{[str(a) for a in args]!r}]; "
        f"exec(open({str(EXAMPLE)!r}).read())"
    )
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path)


def test_the_example_takes_one_observation_and_refuses_what_it_cannot_run_in_one_line(tiny_run, tmp_path, capsys):
    out = tmp_path / "policy.jaxexport"
    assert main(["export", str(tiny_run), "--out", str(out)]) == 0
    obs = observations(1, seed=3)[0]  # one observation [O], as load_policy takes it
    np.save(tmp_path / "one.npy", obs)
    done = run_example(tmp_path, out, tmp_path / "one.npy", tmp_path / "act.npy")
    assert done.returncode == 0 and done.stdout == f"wrote {tmp_path / 'act.npy'} (actions of shape (1,))\n", done
    np.testing.assert_allclose(np.load(tmp_path / "act.npy"), hmp.load_policy(tiny_run)(obs), atol=1e-6)
    np.save(tmp_path / "wide.npy", np.zeros((2, obs.size + 1), np.float32))
    meta = json.loads((tmp_path / "policy.jaxexport.json").read_text())
    for args, message in (
        (
            (out, tmp_path / "wide.npy"),
            f"holds observations of shape (2, {obs.size + 1}); the policy takes ({obs.size},) or (B, {obs.size})",
        ),
        ((tmp_path / "none.jaxexport",), "cannot read"),
        ((out,), "is not the description of an exported policy (KeyError: 'sha256')"),
    ):
        if args == (out,):
            (tmp_path / "policy.jaxexport.json").write_text(
                json.dumps({k: v for k, v in meta.items() if k != "sha256"})
            )
        failed = run_example(tmp_path, *args)
        err = failed.stderr.strip()
        assert failed.returncode == 2 and len(err.splitlines()) == 1 and message in err, err
