"""A new head kind needs one class and ``register_head``, nothing in the learner, the losses or the
mixture: a Laplace head defined here, and only here, trains inside a mixture."""

from __future__ import annotations

import csv
import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import TINY
from hmp.cli import main
from hmp.heads import HEADS, Constraint, make_head, register_head
from hmp.heads.base import scaled_softplus


@dataclasses.dataclass(frozen=True)
class LaplaceHead:
    """Laplace(mean, scale) per action dimension, unbounded like the Gaussian."""

    action_dim: int
    sigma_ini: float = 1.0
    groups: ClassVar[dict[str, Constraint]] = {
        "mean": Constraint("epsilon_mean"),
        "scale": Constraint("epsilon_scale", "init_scale_multiplier"),
    }

    def raw_size(self) -> int:
        return 2 * self.action_dim

    def params(self, raw):
        mean, raw_scale = jnp.split(raw, 2, axis=-1)
        return {"mean": mean, "scale": scaled_softplus(raw_scale, self.sigma_ini, 1e-6)}

    def sample(self, key, params):
        return params["mean"] + params["scale"] * jax.random.laplace(key, params["mean"].shape)

    def log_prob(self, params, action):
        return jnp.sum(-jnp.abs(action - params["mean"]) / params["scale"] - jnp.log(2.0 * params["scale"]), -1)

    def mode(self, params):
        return jnp.clip(params["mean"], -1.0, 1.0)

    def mean(self, params):
        return jnp.clip(params["mean"], -1.0, 1.0)

    def kl(self, p, q, group=None):
        gap = jnp.abs(p["mean"] - q["mean"])
        ratio = p["scale"] / q["scale"]
        return -jnp.log(ratio) + gap / q["scale"] + ratio * jnp.exp(-gap / p["scale"]) - 1.0


@pytest.fixture
def laplace():
    register_head("laplace", LaplaceHead)
    yield
    del HEADS["laplace"]


def test_registered_kind_is_built_from_its_config(laplace):
    head = make_head("laplace", 3, sigma_ini=0.5, c_ini=2.0, n_bins=7)  # takes only its own fields
    assert head == LaplaceHead(3, sigma_ini=0.5)
    with pytest.raises(TypeError, match="first field is action_dim"):
        register_head("bad", dict)


def test_a_head_defined_outside_the_package_trains_in_a_mixture(laplace, tmp_path):
    """Its groups get the bounds and initial multipliers its constraints name; the run learns
    (updates, finite KLs for its groups) and evaluates."""
    run = tmp_path / "run"
    args = [
        "train",
        "--env",
        "dmc:cartpole-swingup",
        "--mixture",
        "gaussian",
        "laplace:sigma_ini=0.5",
        "--steps",
        "1200",
        "--out",
        str(run),
        "--no-progress",
        "--set",
        "eval_every=1200",
        "--set",
        "eval_episodes=1",
        "--set",
        "mpo.init_scale_multiplier=50",
    ]
    for item in TINY:
        args += ["--set", item]
    assert main(args) == 0
    last = list(csv.DictReader(open(run / "metrics.csv")))[-1]
    assert int(last["updates"]) > 0
    for column in ("kl/c1.mean", "kl/c1.scale", "train_resp_1", "eval_return"):
        assert np.isfinite(float(last[column])), column
    # The scale's multiplier started at init_scale_multiplier (50), the mean's at init_multiplier (10);
    # after 100-odd dual steps of about 0.01 each both are still near where they began.
    assert 45 < float(last["multiplier/c1.scale"]) < 55 and float(last["multiplier/c1.mean"]) < 15
