"""The training loop: act with the target policy, store transitions, run scanned learner calls,
evaluate periodically and write the run folder."""
from __future__ import annotations

import math
import time
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from hmp import run_dir
from hmp.actor import Actor
from hmp.config import RunConfig
from hmp.envs import make_env
from hmp.evaluate import run_episodes
from hmp.learner import Learner
from hmp.networks import build_networks
from hmp.replay import SequenceReplay


class NonFiniteError(RuntimeError):
    pass


def _scalar_metrics(metrics: dict) -> dict:
    """Host copies of learner metrics; vector usage split into one column per component."""
    out = {}
    for name, value in jax.device_get(metrics).items():
        value = np.asarray(value)
        if value.ndim:
            out |= {f"train_usage_{i}": float(v) for i, v in enumerate(value)}
        else:
            out[name] = float(value)
    return out


def train(config: RunConfig, run: Path, progress: bool = True) -> list[dict]:
    """Train as ``config`` says, writing into the folder ``run``; returns the evaluation rows."""
    agent, repeat = config.agent, config.action_repeat
    env = make_env(config.env, config.seed, repeat)
    eval_env = make_env(config.env, config.seed + 10_000, repeat)
    spec = env.spec
    run.mkdir(parents=True, exist_ok=True)
    run_dir.write_config(run, config, spec)

    mixture, policy_net, critic_net = build_networks(agent, spec.action_dim)
    learner = Learner(agent, mixture, policy_net, critic_net)
    actor = Actor(mixture, policy_net)
    learner_step, act, greedy = learner.make_step(), actor.make_act(), actor.make_greedy()
    key = jax.random.PRNGKey(config.seed)
    state = learner.init(key, spec.obs_dim)
    act_key = jax.random.fold_in(key, 1)
    replay = SequenceReplay(min(agent.learner.replay_capacity, math.ceil(config.steps / repeat)),
                            spec.obs_dim, spec.action_dim, agent.critic.retrace_steps)
    rng = np.random.default_rng(config.seed)
    writer = run_dir.MetricsWriter(run / run_dir.METRICS)

    lp = agent.learner
    call_period = lp.steps_per_update * lp.updates_per_call  # agent steps between learner calls
    rows, train_metrics, episode_return, recent = [], {}, 0.0, float("nan")
    env_steps, agent_steps, start = 0, 0, time.time()
    next_eval = 0
    bar = tqdm(total=config.steps, unit="env step", disable=not progress, dynamic_ncols=True)
    obs = env.reset()

    def evaluate():
        result = run_episodes(eval_env, greedy, state.target_policy, config.eval_episodes, mixture.num_components)
        row = {"env_steps": env_steps, "eval_return": result.mean, "eval_return_std": result.std,
               **({"eval_success": result.success} if result.success is not None else {}),
               **{f"eval_usage_{i}": u for i, u in enumerate(result.usage)},
               "train_return": recent, "updates": int(state.updates), "wall_time_s": time.time() - start,
               **train_metrics}
        rows.append(row)
        writer.write(row)
        run_dir.plot_curve(run, rows, f"{config.preset} on {config.env} (seed {config.seed})")

    while True:
        if env_steps >= next_eval:
            evaluate()
            next_eval += config.eval_every
        if env_steps >= config.steps:
            break
        action, log_prob, _ = act(state.target_policy, obs, jax.random.fold_in(act_key, agent_steps))
        action = np.asarray(action)
        step = env.step(action)
        replay.add(obs=obs, action=action, reward=step.reward, discount=0.0 if step.terminated else 1.0,
                   end=float(step.terminated or step.truncated), next_obs=step.obs,
                   behaviour_log_prob=float(log_prob))
        episode_return += step.reward
        agent_steps, env_steps = agent_steps + 1, env_steps + repeat
        if step.terminated or step.truncated:
            recent, episode_return, obs = episode_return, 0.0, env.reset()
        else:
            obs = step.obs

        if agent_steps >= lp.min_replay and agent_steps % call_period == 0:
            batches = replay.sample(rng, lp.batch_size, lp.updates_per_call)
            state, metrics = learner_step(state, batches)
            train_metrics = _scalar_metrics(metrics)
            bad = [k for k, v in train_metrics.items() if not np.isfinite(v)]
            if bad:
                raise NonFiniteError(f"non-finite {', '.join(bad)} at learner update {int(state.updates)}"
                                     f" (env step {env_steps})")
        bar.update(repeat)
        if agent_steps % 250 == 0:
            bar.set_postfix(ret=f"{recent:.0f}", sps=f"{env_steps / (time.time() - start):.0f}", refresh=False)
    bar.close()
    run_dir.save_params(run, state.target_policy, state.target_critic)
    env.close()
    eval_env.close()
    return rows
