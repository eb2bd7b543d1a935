"""The training loop: act with the target policy, store transitions, run scanned learner calls,
evaluate periodically, checkpoint between episodes and write the run folder."""
from __future__ import annotations

import math
import time
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from hmp import checkpoint, run_dir
from hmp.actor import Actor
from hmp.checkpoint import NonFiniteError
from hmp.config import RunConfig
from hmp.envs import make_env
from hmp.evaluate import run_episodes
from hmp.learner import Learner
from hmp.networks import build_networks
from hmp.replay import SequenceReplay

__all__ = ["NonFiniteError", "train"]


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


def train(config: RunConfig, run: Path, progress: bool = True,
          resume: checkpoint.Checkpoint | None = None) -> list[dict]:
    """Train as ``config`` says, writing into the folder ``run``; returns the evaluation rows.

    ``resume``: this run's checkpoint (``hmp train --resume``); the run continues from it exactly.
    Raises NonFiniteError for a NaN or Inf, checkpoint.Interrupted after SIGINT or SIGTERM.
    """
    agent, repeat = config.agent, config.action_repeat
    env = make_env(config.env, config.seed, repeat)
    eval_env = make_env(config.env, config.seed + 10_000, repeat)
    spec = env.spec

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
    if resume is None:
        loop = checkpoint.Loop(next_checkpoint=config.checkpoint_every)
        run.mkdir(parents=True, exist_ok=True)
        run_dir.clear(run)
        run_dir.write_config(run, config, spec)
        writer = run_dir.MetricsWriter(run / run_dir.METRICS)
    else:  # everything as it was at the checkpoint (the environments too), before anything is written
        state, act_key, loop = resume.restore(state, replay, rng, env, eval_env)
        writer = run_dir.MetricsWriter(run / run_dir.METRICS, loop.rows)

    lp = agent.learner
    call_period = lp.steps_per_update * lp.updates_per_call  # agent steps between learner calls
    start = time.time() - loop.elapsed_s
    bar = tqdm(total=config.steps, initial=loop.env_steps, unit="env step", disable=not progress,
               dynamic_ncols=True)

    def evaluate():
        result = run_episodes(eval_env, greedy, state.target_policy, config.eval_episodes, mixture.num_components)
        row = {"env_steps": loop.env_steps, "eval_return": result.mean, "eval_return_std": result.std,
               **({"eval_success": result.success} if result.success is not None else {}),
               **{f"eval_usage_{i}": u for i, u in enumerate(result.usage)},
               "train_return": loop.recent_return, "updates": int(state.updates), "wall_time_s": time.time() - start,
               **loop.train_metrics}
        loop.rows.append(row)
        writer.write(row)
        run_dir.plot_curve(run, loop.rows, f"{config.preset} on {config.env} (seed {config.seed})")

    def save_checkpoint(finished: bool = False):
        loop.elapsed_s = time.time() - start
        try:
            tree = checkpoint.capture(config, state, act_key, replay, rng, env, eval_env, loop, finished)
        except NonFiniteError as error:  # never a checkpoint of a broken state: the last one stays
            raise non_finite(str(error)) from None
        checkpoint.save(run, tree)
        loop.saved_at = loop.env_steps

    def non_finite(what: str) -> NonFiniteError:
        kept = (f"the last good checkpoint (env step {loop.saved_at}) is kept in {run}"
                if loop.saved_at is not None else f"no checkpoint was written yet; metrics so far are in {run}")
        return NonFiniteError(f"non-finite {what} (env step {loop.env_steps}); {kept}")

    obs = None  # None between episodes: the next iteration resets the environment
    with checkpoint.StopOnSignal(run, loop) as stop, bar:
        while True:
            if obs is None:
                # Between episodes the environments' state is their random generators alone: the one
                # place where a checkpoint captures the run exactly (hmp/checkpoint.py).
                due = loop.env_steps >= loop.next_checkpoint
                if due:
                    loop.next_checkpoint = (loop.env_steps // config.checkpoint_every + 1) * config.checkpoint_every
                if due or stop.signum:
                    save_checkpoint()
                if stop.signum:  # SIGINT or SIGTERM came during the episode
                    raise stop.interrupted()
                obs = env.reset()
                if not np.isfinite(obs).all():
                    raise non_finite("observation from the environment's reset")
            if loop.env_steps >= loop.next_eval:
                evaluate()
                loop.next_eval += config.eval_every
            if loop.env_steps >= config.steps:
                break
            action, log_prob, _ = act(state.target_policy, obs, jax.random.fold_in(act_key, loop.agent_steps))
            action = np.asarray(action)
            step = env.step(action)
            if not math.isfinite(step.reward):  # stop before it enters the replay
                raise non_finite("reward from the environment")
            if not np.isfinite(step.obs).all():
                raise non_finite("observation from the environment")
            replay.add(obs=obs, action=action, reward=step.reward, discount=0.0 if step.terminated else 1.0,
                       end=float(step.terminated or step.truncated), next_obs=step.obs,
                       behaviour_log_prob=float(log_prob))
            loop.episode_return += step.reward
            loop.agent_steps, loop.env_steps = loop.agent_steps + 1, loop.env_steps + repeat
            if step.terminated or step.truncated:
                loop.recent_return, loop.episode_return, obs = loop.episode_return, 0.0, None
            else:
                obs = step.obs

            if loop.agent_steps >= lp.min_replay and loop.agent_steps % call_period == 0:
                batches = replay.sample(rng, lp.batch_size, lp.updates_per_call)
                state, metrics = learner_step(state, batches)
                loop.train_metrics = _scalar_metrics(metrics)
                bad = [k for k, v in loop.train_metrics.items() if not np.isfinite(v)]
                if bad:
                    raise non_finite(f"{', '.join(bad)} at learner update {int(state.updates)}")
            bar.update(repeat)
            if loop.agent_steps % 250 == 0:
                bar.set_postfix(ret=f"{loop.recent_return:.0f}",
                                sps=f"{loop.env_steps / (time.time() - start):.0f}", refresh=False)
    run_dir.save_params(run, state.target_policy, state.target_critic)
    save_checkpoint(finished=True)  # after the parameters: a finished checkpoint means they are there
    env.close()
    eval_env.close()
    return loop.rows
