"""The memory a run needs, estimated before it starts: a config that cannot fit this machine is
refused in one line naming the fields that make it large, instead of the OS killing the process
part-way (exit 137, no message).

The estimate counts float32 numbers and leaves out what is small or hard to foresee (XLA's
temporaries, the compiled programs, Python itself), so it is a lower bound: a refused config
needs at least this much.

- parameters: each network's weights (policy heads, selector, critic) in their copies: online,
  target and the actor's, the gradient and Adam's two moments;
- replay: one stored transition per agent step up to ``replay_capacity``;
- per-update arrays: a learner call's batches (updates_per_call x T x B sequences) and the largest
  arrays of one update, the E-step's critic pass over N sampled actions per state and the
  policies' activations on the T x B states, each kept once for the gradient.

Everything per seed (``--seeds`` trains S copies).
"""

from __future__ import annotations

import math
import os

from hmp.config import RunConfig
from hmp.heads import make_head

FLOAT = 4  # bytes
POLICY_COPIES, CRITIC_COPIES = 6, 5  # online, target (+ the actor's, policy), gradient, two Adam moments


def _mlp(sizes: list[int]) -> int:
    """Weights and biases of an MLP through ``sizes``."""
    return sum((a + 1) * b for a, b in zip(sizes, sizes[1:]))


def estimate(config: RunConfig, obs_dim: int, action_dim: int) -> dict[str, float]:
    """Bytes per part of one seed, keyed by what drives the part (see the module docstring)."""
    agent, lp = config.agent, config.agent.learner
    heads = [
        make_head(h.kind, action_dim, sigma_ini=h.sigma_ini, c_ini=h.c_ini, n_bins=h.n_bins) for h in agent.components
    ]
    policy = sum(_mlp([obs_dim, *h.layers, head.raw_size()]) for h, head in zip(agent.components, heads))
    components = len(agent.components)
    selector = _mlp([obs_dim, *agent.selector.layers, components]) if agent.selector.conditional else components
    critic = _mlp([obs_dim + action_dim, *agent.critic.layers, 1])
    states = (agent.critic.retrace_steps + 1) * lp.batch_size  # T x B per update
    transition = 2 * obs_dim + action_dim + 4  # obs, next obs, action, reward, discount, end, log-density
    widest_critic = max(agent.critic.layers)
    policy_activations = states * sum(sum(h.layers) + head.raw_size() for h, head in zip(agent.components, heads))
    return {
        "the policy's parameters and activations (agent.components: their layers and number)": FLOAT
        * (POLICY_COPIES * (policy + selector) + policy_activations),
        "the critic's parameters (agent.critic.layers)": FLOAT * CRITIC_COPIES * critic,
        "the replay (agent.learner.replay_capacity, steps)": FLOAT
        * transition
        * min(lp.replay_capacity, math.ceil(config.steps / config.action_repeat)),
        "the learner's per-update arrays (agent.learner.batch_size, agent.mpo.num_samples, agent.critic.layers, "
        "agent.learner.updates_per_call)": FLOAT
        * (
            lp.updates_per_call * states * transition
            + agent.mpo.num_samples * states * widest_critic
            + agent.mpo.num_samples * states * action_dim * components
        ),
    }


def machine_memory() -> float:
    """Bytes of memory this process may use: the machine's, or its container's limit where lower."""
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    try:
        with open("/sys/fs/cgroup/memory.max") as file:  # cgroup v2; "max" where there is no limit
            limit = file.read().strip()
        return min(total, int(limit)) if limit.isdigit() else total
    except OSError:
        return total


def check(config: RunConfig, obs_dim: int, action_dim: int, seeds: int = 1, memory: float | None = None) -> None:
    """ValueError (one line) where the estimate for ``seeds`` seeds exceeds ``memory`` (default
    ``machine_memory()``), naming the largest part and its fields."""
    memory = machine_memory() if memory is None else memory
    parts = {name: seeds * size for name, size in estimate(config, obs_dim, action_dim).items()}
    need = sum(parts.values())
    if need > memory:
        largest = max(parts, key=parts.get)
        each = f" for {seeds} seeds" if seeds > 1 else ""
        raise ValueError(
            f"this config needs at least {need / 2**30:.1f} GiB of memory{each}, more than the "
            f"{memory / 2**30:.1f} GiB here; most of it ({parts[largest] / 2**30:.1f} GiB) is {largest}: "
            "lower them"
        )
