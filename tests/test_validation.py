"""One validation pass over the resolved config, before anything is written: every value that
used to train silently wrong or fail after writing files is refused with one line naming the
field and its allowed range, exit status 2, and no folder; random overrides either train or are
refused that way (hypothesis)."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import shutil
import typing

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import TINY
from hmp.cli import main
from hmp.config import (
    COUNT,
    AgentConfig,
    CriticConfig,
    HeadConfig,
    LearnerConfig,
    MPOConfig,
    Range,
    RunConfig,
    SelectorConfig,
    check_ranges,
    config_class,
    is_numeric,
    ranged,
)
from hmp.loop import MAX_SEEDS
from hmp.presets import preset

# 400 env steps at action repeat 4: 100 agent steps, learning from agent step 20 (20 learner calls).
SHORT = TINY + [
    "learner.min_replay=20",
    "learner.updates_per_call=2",
    "action_repeat=4",
    "eval_every=400",
    "eval_episodes=1",
    "components.0.layers=[16]",
]


def train_args(out, overrides=(), extra=()) -> list[str]:
    args = ["train", "--preset", "mpo", "--steps", "400", "--no-progress", "--out", str(out), *extra]
    for item in SHORT + list(overrides):
        args += ["--set", item]
    return args


def refused(capsys, args, out) -> str:
    """Run ``args``; assert exit 2, one ``hmp: error:`` line and no ``out``; return the line."""
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("hmp: error: ") and "hmp: error: hmp" not in err, err
    assert not out.exists()
    return err


@pytest.mark.parametrize(
    "override, message",
    [
        ("learner.steps_per_update=0", "agent.learner.steps_per_update must be an integer >= 1, got 0"),
        ("learner.updates_per_call=0", "agent.learner.updates_per_call must be an integer >= 1, got 0"),
        ("learner.replay_capacity=0", "agent.learner.replay_capacity must be an integer >= 1, got 0"),
        ("critic.retrace_steps=100000", "agent.critic.retrace_steps must be in [1, 20] (at most learner.min_replay"),
        ("learner.replay_capacity=5", "agent.critic.retrace_steps must be in [1, 5] (at most learner.replay_capacity"),
        ("components.0.sigma_ini=1e999", "agent.components.0.sigma_ini must be a finite number > 0, got inf"),
        ("critic.learning_rate=0", "agent.critic.learning_rate must be a finite number > 0, got 0.0"),
        ("critic.learning_rate=-1", "agent.critic.learning_rate must be a finite number > 0, got -1.0"),
        ("mpo.epsilon=-1", "agent.mpo.epsilon must be a finite number > 0, got -1.0"),
        ("selector.epsilon=-1", "agent.selector.epsilon must be a finite number > 0, got -1.0"),
        ("mpo.init_temperature=-1", "agent.mpo.init_temperature must be a finite number > 0, got -1.0"),
        ("learner.target_update_period=0", "agent.learner.target_update_period must be an integer >= 1, got 0"),
        ("learner.grad_clip=-1", "agent.learner.grad_clip must be a finite number > 0, got -1.0"),
        ("critic.discount=5", "agent.critic.discount must be a finite number in (0, 1], got 5.0"),
        ("critic.discount=0", "agent.critic.discount must be a finite number in (0, 1], got 0.0"),
        ("critic.retrace_lambda=1.5", "agent.critic.retrace_lambda must be a finite number in [0, 1], got 1.5"),
        ("action_repeat=1000000", "action_repeat must be in [1, 400] (steps"),
        ("critic.layers=[32,0]", "agent.critic.layers must be an integer >= 1, got (32, 0)"),
        ("seed=-1", "seed must be an integer in [0, "),
    ],
)
def test_each_probed_value_is_refused_naming_the_field_and_range(override, message, tmp_path, capsys):
    assert message in refused(capsys, train_args(tmp_path / "run", [override]), tmp_path / "run")


def test_mixture_with_an_infinite_scale_is_refused(tmp_path, capsys):
    err = refused(
        capsys, train_args(tmp_path / "run", extra=["--mixture", "gaussian:sigma_ini=1e999"]), tmp_path / "run"
    )
    assert "agent.components.0.sigma_ini must be a finite number > 0, got inf" in err


def test_config_file_with_nan_is_refused(tmp_path, capsys):
    assert main(["train", "--print-config"]) == 0
    data = json.loads(capsys.readouterr().out)
    data["agent"]["critic"]["learning_rate"] = math.nan  # json writes NaN, which json reads back
    (tmp_path / "config.json").write_text(json.dumps(data))
    err = refused(
        capsys, ["train", "--config", str(tmp_path / "config.json"), "--out", str(tmp_path / "run")], tmp_path / "run"
    )
    assert "agent.critic.learning_rate must be a finite number > 0, got nan" in err


@pytest.mark.parametrize(
    "spec, message",
    [
        ("0-100000", f"100001 seeds, at most {MAX_SEEDS} train in one process (each keeps its environments"),
        ("0-1000000000000", f"1000000000001 seeds, at most {MAX_SEEDS}"),  # counted, never listed
        ("2147483648", "expected distinct seeds in [0, 2147483647]"),
    ],
)
def test_seeds_per_process_and_seed_values_are_bounded(spec, message, tmp_path, capsys):
    err = refused(capsys, train_args(tmp_path / "run", extra=["--seeds", spec]), tmp_path / "run")
    assert message in err


CONFIG_CLASSES = (RunConfig, AgentConfig, HeadConfig, SelectorConfig, MPOConfig, CriticConfig, LearnerConfig)


def test_every_numeric_field_declares_a_range():
    """Every int, float and tuple-of-int field of every config class has its Range in its metadata
    (``ranged``), and the default config of every preset, mixture kinds included, lies in them."""
    for cls in CONFIG_CLASSES:
        hints = typing.get_type_hints(cls)
        numeric = [field for field in dataclasses.fields(cls) if is_numeric(hints[field.name])]
        assert numeric or cls is AgentConfig, cls
        for field in numeric:
            assert isinstance(field.metadata.get("range"), Range), f"{cls.__name__}.{field.name}"
    assert {f.name for f in dataclasses.fields(RunConfig) if "range" in f.metadata} >= {"seed", "steps"}
    for name in ("hmp-nkcd", "ddpg", "hmp-random:seed=1,k=4"):
        check_ranges(RunConfig(agent=preset(name)))


def test_a_config_class_with_a_numeric_field_without_a_range_is_refused_when_defined():
    with pytest.raises(TypeError, match=r"Probe.new_rate: a numeric config field declares its range"):

        @config_class
        class Probe:
            counted: int = ranged(1, COUNT)
            new_rate: float = 1e-3


# Each field with a value inside its range first (trains; hypothesis starts from first choices),
# then values outside it (refused); the valid ones keep the run tiny.
CANDIDATES = {
    "critic.learning_rate": [1e-3, 0, -1, math.inf],
    "critic.discount": [0.9, 0, 5, -0.5],
    "critic.retrace_lambda": [0.5, -0.1, 1.5],
    "critic.retrace_steps": [5, 0, 100000],
    "mpo.epsilon": [0.05, 0, -1],
    "mpo.init_temperature": [1.0, -1, 0],
    "mpo.num_samples": [2, 0],
    "mpo.epsilon_mean": [1e-2, 0],
    "selector.epsilon": [1e-2, -1],
    "selector.learning_rate": [1e-3, 0],
    "learner.target_update_period": [5, 0, -3],
    "learner.grad_clip": [10.0, -1, 0],
    "learner.steps_per_update": [1, 0],
    "learner.updates_per_call": [1, 0],
    "learner.replay_capacity": [60, 0, 3],
    "learner.batch_size": [4, 0],
    "learner.min_replay": [30, 0],
    "components.0.sigma_ini": [0.5, 0, math.inf],
    "action_repeat": [8, 0, 1000000],
    "eval_episodes": [1, 0],
    "checkpoint_every": [200, 0],
}
OVERRIDES = st.lists(st.sampled_from(sorted(CANDIDATES)), min_size=1, max_size=2, unique=True).flatmap(
    lambda keys: st.tuples(*[st.sampled_from(CANDIDATES[key]).map(lambda v, k=key: f"{k}={v!r}") for key in keys])
)
OUTCOMES: list[tuple] = []


@settings(max_examples=5, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
@given(overrides=OVERRIDES)
def _train_or_refuse(tmp_path, capsys, overrides):
    out = tmp_path / "run"
    shutil.rmtree(out, ignore_errors=True)
    status = main(train_args(out, overrides))
    err = capsys.readouterr().err.strip()
    OUTCOMES.append((overrides, status))
    if status == 2:
        assert len(err.splitlines()) == 1 and err.startswith("hmp: error: ") and not out.exists(), (overrides, err)
        assert any(override.partition("=")[0].split(".")[-1] in err for override in overrides), (overrides, err)
    else:
        assert status == 0, (overrides, err)
        rows = list(csv.DictReader(open(out / "metrics.csv")))
        assert int(rows[-1]["env_steps"]) == 400 and all(math.isfinite(float(r["eval_return"])) for r in rows)


def test_random_overrides_either_train_or_are_refused_before_anything_is_written(tmp_path, capsys):
    OUTCOMES.clear()
    _train_or_refuse(tmp_path, capsys)
    assert {status for _, status in OUTCOMES} == {0, 2}, OUTCOMES  # both branches ran


@pytest.mark.parametrize(
    "extra, named",
    [
        (["--mixture", "gaussian:layers=1000000000"], "the policy's parameters and activations"),
        (["--set", "learner.batch_size=100000"], "the learner's per-update arrays (agent.learner.batch_size"),
        (["--set", "mpo.num_samples=100000000"], "agent.mpo.num_samples"),
        (["--preset", "hmp-random:k=10000"], "agent.components: their layers and number"),
    ],
)
def test_a_config_too_large_for_this_machine_is_refused_naming_its_fields(extra, named, tmp_path, monkeypatch, capsys):
    from hmp import budget

    monkeypatch.setattr(budget, "machine_memory", lambda: 4 * 2**30)  # the same on every machine
    out = tmp_path / "run"
    err = refused(capsys, ["train", "--preset", "mpo", "--out", str(out), *extra], out)  # default sizes otherwise
    assert "this config needs at least" in err and "more than the 4.0 GiB here" in err and named in err, err


def test_the_estimate_grows_with_the_seeds_and_passes_the_defaults():
    from hmp import budget

    config = RunConfig(agent=preset("hmp-nkcd"))
    one = sum(budget.estimate(config, obs_dim=5, action_dim=1).values())
    assert 2**20 < one < 2**30  # MBs: the default run fits any machine hmp runs on
    budget.check(config, 5, 1, seeds=32, memory=40 * one)
    with pytest.raises(ValueError, match="for 32 seeds"):
        budget.check(config, 5, 1, seeds=32, memory=20 * one)


def test_steps_have_an_upper_bound(tmp_path, capsys):
    out = tmp_path / "run"
    args = train_args(out)
    args[args.index("--steps") + 1] = str(10**23)
    assert "steps must be an integer in [1, 10000000000], got " in refused(capsys, args, out)
