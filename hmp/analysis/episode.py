"""One deterministic evaluation episode seen from inside the mixture (the paper's Figure 2).

Each agent step records the selector probabilities piH(i|s), every component's mean action
E_i[a|s], the executed action (by the run's ``eval_action`` rule, ``Actor.make_policy``: by
default the mode of the component whose mode the critic values highest), the component that acted
and the reward. The figure stacks the selector probabilities over time above one panel per action
dimension, where the executed action is coloured by the component that acted.

Shape legend: T agent steps, M components, D action dims, O observation dims.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hmp.analysis.plotting import component_colors, plt, save
from hmp.analysis.runs import component_labels
from hmp.evaluate import episode_cap, load_saved

EVAL_SEED = 12345  # the environment seed of `hmp eval`


@dataclasses.dataclass(frozen=True)
class Episode:
    labels: tuple[str, ...]  # [M] "0 gaussian", ...
    obs: np.ndarray  # [T, O] the state each action was chosen in
    probs: np.ndarray  # [T, M] selector probabilities
    component_means: np.ndarray  # [T, M, D] each component's mean action
    action: np.ndarray  # [T, D] executed action (the run's eval_action rule)
    acted: np.ndarray  # [T] int, the component that acted (the most probable one, the critic's pick under "critic")
    reward: np.ndarray  # [T] per agent step (summed over the action repeat)


def record_episodes(run, episodes: int = 1, seed: int = EVAL_SEED, max_steps: int | None = None) -> list[Episode]:
    """Roll out ``episodes`` deterministic episodes of the run folder's saved policy, one
    environment seeded with ``seed``; ``max_steps`` cuts each after that many agent steps."""
    if episodes < 1 or (max_steps is not None and max_steps < 1):
        raise ValueError(f"episodes and max_steps must be >= 1, got {episodes} and {max_steps}")
    saved = load_saved(run, seed)
    config, env, mixture, policy_net, params = saved.config, saved.env, saved.mixture, saved.policy_net, saved.params
    act, acting = saved.actor.make_policy(config.eval_action), saved.acting_params(config.eval_action)
    greedy = lambda params, obs: act(acting, obs, None, 0)  # noqa: E731  (deterministic: no key)

    @jax.jit
    def inspect(params, obs):
        dist = policy_net.apply(params, obs)
        means = jnp.stack([head.mean(p) for head, p in zip(mixture.heads, dist["components"])])
        return jnp.exp(dist["selector"]), means

    labels = tuple(component_labels(config))
    cap = episode_cap(config, env.spec)  # an environment without a time limit: cut as its evaluations were
    max_steps = cap if max_steps is None else max_steps if cap is None else min(max_steps, cap)
    try:
        return [_episode(env, greedy, inspect, params, labels, max_steps) for _ in range(episodes)]
    finally:
        env.close()


def _episode(env, greedy, inspect, params, labels, max_steps) -> Episode:
    obs, done, steps = env.reset(), False, []
    while not done and (max_steps is None or len(steps) < max_steps):
        action, acted = greedy(params, obs)
        probs, means = inspect(params, obs)
        step = env.step(np.asarray(action))
        steps.append((obs, probs, means, action, acted, step.reward))
        obs, done = step.obs, step.terminated or step.truncated
    obs, probs, means, action, acted, reward = (np.stack([np.asarray(x) for x in column]) for column in zip(*steps))
    return Episode(labels, obs, probs, means, action, acted.astype(np.int64), reward.astype(np.float64))


def plot_episode(episode: Episode, path: Path, title: str) -> Path:
    """Selector probabilities (stacked) over time on top; below, per action dimension, each
    component's mean action (thin lines) and the executed action (dots in the colour of the
    component that acted)."""
    M, D = episode.probs.shape[1], episode.action.shape[1]
    colors = np.array(component_colors(M))
    t = np.arange(len(episode.action))
    fig, axes = plt.subplots(1 + D, 1, figsize=(8, 2.5 + 1.3 * D), sharex=True, squeeze=False)
    axes = axes[:, 0]
    axes[0].stackplot(t, episode.probs.T, labels=episode.labels, colors=colors)
    axes[0].set(ylabel="piH(i|s)", ylim=(0, 1), title=f"{title}: return {episode.reward.sum():.1f}")
    axes[0].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1))
    for d, ax in enumerate(axes[1:]):
        for i in range(M):
            ax.plot(t, episode.component_means[:, i, d], color=colors[i], lw=0.7, alpha=0.5)
        ax.scatter(t, episode.action[:, d], c=colors[episode.acted], s=4)
        ax.set(ylabel=f"a[{d}]", ylim=(-1.05, 1.05))
    axes[-1].set_xlabel("agent step")
    return save(fig, path)
