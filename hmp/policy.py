"""A trained policy to take away: numpy in, numpy out (``load_policy``), and a serialised copy
that runs with jax alone (``export``).

Actions are in hmp's action space [-1, 1]^D; an environment made by ``hmp.envs.make_env`` takes
them as they are, any other needs them rescaled to its bounds (``hmp.envs.base.rescale``).
Observations are the flat float32 vectors of ``make_env`` (a Dict observation flattened in key
order). The deterministic action is the run's ``eval_action`` rule unless another is asked for
(``Actor.make_policy``: by default the mode of the component whose mode the critic values highest).

Shape legend: B states, O observation dims, D action dims.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hmp import __version__, run_dir
from hmp.actor import Actor, acting_params
from hmp.config import EVAL_ACTIONS, RunConfig
from hmp.networks import build_networks

EXPORT_FORMAT = 1  # version of the .json description written next to an exported policy


@dataclasses.dataclass(frozen=True)
class Policy:
    """``policy(obs)``: the deterministic action; ``policy.sample(obs, rng)``: a component drawn
    from the selector, then an action from it. ``obs`` is [O] or [B, O]; actions [D] or [B, D]."""

    config: RunConfig
    obs_dim: int
    action_dim: int
    rule: str  # the deterministic rule: one of hmp.config.EVAL_ACTIONS
    params: dict  # the policy's parameters
    # What the deterministic rule acts with (hmp.actor.acting_params): params, with the critic's for "critic".
    acting: object
    _deterministic: object = dataclasses.field(repr=False)
    _sampled: object = dataclasses.field(repr=False)

    def _check(self, obs) -> np.ndarray:
        obs = np.asarray(obs, np.float32)
        if obs.shape[-1:] != (self.obs_dim,) or obs.ndim not in (1, 2):
            raise ValueError(
                f"expected an observation of shape ({self.obs_dim},) or (B, {self.obs_dim}), got {obs.shape}"
            )
        return obs

    def __call__(self, obs) -> np.ndarray:
        action, _ = self._deterministic(self.acting, self._check(obs), None, 0)
        return np.asarray(action)

    def sample(self, obs, rng: np.random.Generator | int) -> np.ndarray:
        """``rng``: a numpy Generator (one draw from it seeds the JAX key) or an integer seed."""
        seed = int(rng.integers(2**31)) if isinstance(rng, np.random.Generator) else int(rng)
        action, _ = self._sampled(self.params, self._check(obs), jax.random.PRNGKey(seed), 0)
        return np.asarray(action)


def load_policy(run, action: str | None = None) -> Policy:
    """The final policy of a finished run folder (its params.msgpack), acting by ``action``
    (one of hmp.config.EVAL_ACTIONS; default the run's eval_action)."""
    recorded = run_dir.read_config(run)
    config, spec = recorded.config, recorded.env_spec
    rule = action or config.eval_action
    if rule not in EVAL_ACTIONS:
        raise ValueError(f"deterministic action rule must be one of {', '.join(EVAL_ACTIONS)}, got {rule!r}")
    mixture, policy_net, critic_net = build_networks(config.agent, spec["action_dim"])
    actor = Actor(mixture, policy_net, critic_net)
    params, critic = jax.tree.map(
        jnp.asarray, run_dir.load_trained_params(run, policy_net, critic_net, spec["obs_dim"], spec["action_dim"])
    )
    return Policy(
        config,
        spec["obs_dim"],
        spec["action_dim"],
        rule,
        params,
        acting_params(rule, params, critic),
        actor.make_policy(rule),
        actor.make_policy("sample"),
    )


def check_export_target(out, overwrite: bool = False) -> None:
    """Refuse (ValueError) to export onto a folder, onto a file of a run folder (its parameters,
    checkpoint, config, ...: ``run_dir.RUN_FILES``), or onto an existing file unless ``overwrite``;
    the same for the description beside it."""
    out = Path(out)
    if out.is_dir():
        raise ValueError(f"--out {out} is a folder; give a file name, e.g. {out / 'policy.jaxexport'}")
    for file in (out, out.with_name(out.name + ".json")):
        if file.name in run_dir.RUN_FILES + (run_dir.LOCK,) and run_dir.holds_run(file.parent):
            raise ValueError(f"--out: {file} is a file of the run folder {file.parent}; export elsewhere")
        if file.exists() and not overwrite:
            raise ValueError(f"{file} exists; give --overwrite to replace it")


def export(run, out, action: str | None = None, overwrite: bool = False) -> dict:
    """Serialise the deterministic policy of ``run`` with ``jax.export`` (parameters baked in,
    any batch size) to ``out``, and describe it in ``out`` + ".json" (shapes, rule, SHA-256 of the
    file, versions). Returns that description. ``overwrite``: replace existing files (see
    ``check_export_target``)."""
    check_export_target(out, overwrite)
    policy = load_policy(run, action)

    def act(obs):  # [B, O] -> [B, D]
        return policy._deterministic(policy.acting, obs, None, 0)[0]

    batch = jax.export.symbolic_shape("b")[0]
    exported = jax.export.export(jax.jit(act))(jax.ShapeDtypeStruct((batch, policy.obs_dim), jnp.float32))
    data = exported.serialize()
    out = Path(out)
    run_dir.atomic_write(out, bytes(data))
    meta = {
        "format": EXPORT_FORMAT,
        "file": out.name,
        "sha256": hashlib.sha256(data).hexdigest(),
        "obs_dim": policy.obs_dim,
        "action_dim": policy.action_dim,
        "rule": policy.rule,
        "env": policy.config.env,
        "preset": policy.config.preset,
        "action_space": "[-1, 1] per dimension",
        "versions": {"hmp": __version__, "jax": jax.__version__},
    }
    run_dir.atomic_write(out.with_name(out.name + ".json"), json.dumps(meta, indent=2).encode())
    return meta
