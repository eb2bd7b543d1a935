"""The training loop: act with the target policy, store transitions, run scanned learner calls,
evaluate periodically, checkpoint (between episodes, or at any step where the environment allows)
and write the run folder.

Several seeds train in one process, in lockstep (``train_seeds``): every seed has its own
environments, replay, numpy generator, keys and run folder, and the learner states of all seeds
are stacked along a leading seed axis S and updated by one vmapped, jitted call; the actors'
forward passes are vmapped the same way. A seed therefore sees exactly the sequence of events its
own run would (same resets, same learner-call steps, same evaluations), so its results match a
separate run with that seed up to float rounding. One seed is the case S = 1 (``train_seed``).

The step counters are the loop's, held once (checkpoint.Counters); each seed keeps its own
bookkeeping (checkpoint.Progress: returns, learner metrics, metrics rows). Everything a run opens
(environments, metric writers) is closed when it ends, however it ends. A NaN or Inf stops it with
NonFiniteError, a signal with signals.Interrupted, each after writing what it can.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from hmp import checkpoint, run_dir
from hmp.actor import Actor, acting_params
from hmp.checkpoint import Counters, Progress
from hmp.config import RunConfig
from hmp.envs import EnvFault, make_env
from hmp.evaluate import cap_note, episode_cap, run_episodes
from hmp.learner import Learner
from hmp.loggers import open_loggers
from hmp.networks import build_networks
from hmp.replay import SequenceReplay
from hmp.signals import StopOnSignal

__all__ = ["NonFiniteError", "train_seed", "train_seeds"]


class NonFiniteError(RuntimeError):
    """A NaN or Inf in a loss, a parameter or the environment's output stopped the run."""


# Learner metrics with one value per component [M], and the metrics.csv columns they become.
_PER_COMPONENT = {"selector_usage": "train_usage", "responsibility": "train_resp", "own_share": "train_self"}


def _scalar_metrics(metrics) -> dict:
    """Host copies of one seed's learner metrics (learner.LearnerMetrics): per-component ones split
    into one column each, per-group ones named ``<field>/<group>``."""
    out = {}
    for name, value in metrics._asdict().items():
        if value is None:  # a metric this config does not have (LearnerMetrics.selector_temperature)
            continue
        if isinstance(value, dict):
            out |= {f"{name}/{group}": float(v) for group, v in value.items()}
        elif name in _PER_COMPONENT:
            out |= {f"{_PER_COMPONENT[name]}_{i}": float(v) for i, v in enumerate(np.asarray(value))}
        else:
            out[name] = float(value)
    return out


def evaluation_seed(seed: int) -> int:
    """The evaluation environment's seed for run seed ``seed``: from its own SeedSequence stream,
    in [2^31, 2^32), so it never equals a run seed (all below 2^31) nor another run's training env."""
    return 2**31 + int(np.random.SeedSequence(seed, spawn_key=(1,)).generate_state(1)[0] >> 1)


def seed_slice(tree, i: int):
    """Seed i's part of a pytree stacked along a leading seed axis."""
    return jax.tree.map(lambda x: x[i], tree)


def stack_seeds(trees: list, xp=np):
    """Stack the seeds' pytrees along a new leading axis (numpy on the host, or jax.numpy)."""
    return jax.tree.map(lambda *xs: xp.stack(xs), *trees)


@dataclasses.dataclass
class _Seed:
    """Everything one seed owns besides its slice of the stacked learner state."""

    config: RunConfig
    run: Path
    env: object
    eval_env: object
    replay: SequenceReplay
    rng: np.random.Generator  # samples its replay
    act_key: jax.Array
    progress: Progress
    writer: run_dir.MetricsWriter | None = None
    obs: np.ndarray | None = None  # None between episodes: the next iteration resets the environment

    @property
    def capturable(self) -> bool:
        """Whether a checkpoint can capture this seed now: between episodes, or at any step where
        its environment resumes mid-episode."""
        return self.obs is None or getattr(self.env, "resumes_mid_episode", False)


def first_learner_call(config: RunConfig) -> int:
    """The agent step of the run's first learner call: the first multiple of the call period
    (steps_per_update x updates_per_call agent steps) once the replay holds ``min_replay``."""
    lp = config.agent.learner
    period = lp.steps_per_update * lp.updates_per_call
    return math.ceil(lp.min_replay / period) * period


def never_learns(config: RunConfig) -> str | None:
    """Why a run with this config would end before its first learner call, None where it learns."""
    agent_steps, first = math.ceil(config.steps / config.action_repeat), first_learner_call(config)
    if agent_steps >= first:
        return None
    return (
        f"the learner never runs: {agent_steps} agent steps (steps / action_repeat) do not reach "
        f"learner.min_replay {config.agent.learner.min_replay}"
        + ("" if first == config.agent.learner.min_replay else f" and the learner call at agent step {first}")
        + "; raise --steps or lower learner.min_replay to train"
    )


# Seeds in one process: each holds its own environments and replay buffer in this process's memory,
# and the vectorised learner's time grows linearly with them (docs/BENCHMARKS.md). More: more processes.
MAX_SEEDS = 32


def check_seed_count(count: int, given: str = "seeds") -> None:
    """Refuse (ValueError) more than MAX_SEEDS seeds in one process; ``given`` names them in the message."""
    if count > MAX_SEEDS:
        raise ValueError(
            f"{given}: {count} seeds, at most {MAX_SEEDS} train in one process (each keeps its "
            "environments and replay buffer in memory, and the learner's time grows with them); "
            "split them over several runs"
        )


def check_group(configs: list[RunConfig]) -> None:
    """Seeds trained together: at least one, at most MAX_SEEDS, distinct, and differing in their
    seed alone (one network shape, one schedule)."""
    if not configs:
        raise ValueError("no seeds to train")
    check_seed_count(len(configs))
    base = dataclasses.replace(configs[0], seed=0, out=None)
    for config in configs[1:]:
        if dataclasses.replace(config, seed=0, out=None) != base:
            raise ValueError("seeds trained together must share one config apart from the seed")
    seeds = [c.seed for c in configs]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct, got {seeds}")


def actor_copier():
    """``tree -> a copy of it on the actor's device``, a device the learner does not use, so that
    acting need not wait for a learner call in flight (XLA runs one computation at a time per
    device): the host CPU when the learner runs on an accelerator, the second CPU device when it
    runs on the first (hmp/__init__.py asks XLA for two). Else the learner's own device."""
    learner_device, cpus = jax.devices()[0], jax.devices("cpu")
    spare = [d for d in cpus if d != learner_device]
    if spare:
        return lambda tree: jax.device_put(tree, spare[0])
    return lambda tree: jax.tree.map(jnp.copy, tree)  # a copy: the learner call donates the original


class PhaseTimer:
    """Wall seconds spent in each phase of the training loop (``with timer("act"): ...``), for the
    benchmark's breakdown of a training second. JAX dispatches asynchronously: a learner call's time
    lands where its results are fetched (``jax.device_get``), which is inside the same phase."""

    def __init__(self):
        self.seconds: dict[str, float] = collections.defaultdict(float)

    @contextlib.contextmanager
    def __call__(self, phase: str):
        begin = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[phase] += time.perf_counter() - begin


def train_seed(
    config: RunConfig,
    run: Path,
    progress: bool = True,
    resume: checkpoint.Checkpoint | None = None,
    timer: PhaseTimer | None = None,
) -> list[dict]:
    """Train one seed into the folder ``run``; returns its evaluation rows (see ``train_seeds``)."""
    return train_seeds([config], [run], progress, None if resume is None else [resume], timer)[0]


def train_seeds(
    configs: list[RunConfig],
    runs: list[Path],
    progress: bool = True,
    resume: list[checkpoint.Checkpoint] | None = None,
    timer: PhaseTimer | None = None,
) -> list[list[dict]]:
    """Train the seeds of ``configs`` together, seed i into the folder ``runs[i]``; returns each
    seed's evaluation rows.

    ``resume``: each seed's checkpoint (``hmp train --resume``); the run continues from them exactly.
    ``timer``: a PhaseTimer that collects the time per phase (benchmarks/learner_speed.py).
    Raises NonFiniteError for a NaN or Inf, signals.Interrupted after SIGINT or SIGTERM.
    """
    check_group(configs)
    with contextlib.ExitStack() as opened:  # closes what the run opened, however it ends
        training = _Training(configs, runs, resume, PhaseTimer() if timer is None else timer, opened)
        return training.run(progress)


class _Training:
    """One ``train_seeds`` call: the seeds, their stacked learner state and the loop's phases.

    ``run`` is the loop; each phase is a method: ``checkpoint_if_due`` (where every seed can be
    captured), ``reset_episodes``, then ``evaluate_if_due``, ``act`` (one agent step of every seed),
    ``learn_if_due`` (a learner call every ``call_period`` agent steps), and ``finish``.
    """

    def __init__(
        self, configs: list[RunConfig], runs: list[Path], resume, timer: PhaseTimer, opened: contextlib.ExitStack
    ):
        self.first, self.resume, self.timer, self.opened = configs[0], resume, timer, opened
        agent, repeat, self.lp = self.first.agent, self.first.action_repeat, self.first.agent.learner
        # Per seed: the training environment, then the evaluation one (its seed from its own stream).
        envs = [
            (self.open(make_env(c.env, c.seed, repeat)), self.open(make_env(c.env, evaluation_seed(c.seed), repeat)))
            for c in configs
        ]
        self.spec = spec = envs[0][0].spec
        self.mixture, policy_net, critic_net = build_networks(agent, spec.action_dim)
        learner = Learner(agent, self.mixture, policy_net, critic_net)
        actor = Actor(self.mixture, policy_net, critic_net)
        self.learner_step, act_one = learner.make_step(vectorised=True), actor.make_act(agent.behaviour)
        self.deterministic, self.sampled = actor.make_policy(self.first.eval_action), actor.make_policy("sample")
        # [S] params, [S, O] observations, [S] actor keys, the agent step -> [S, D] actions, [S] log-densities
        self.act_call = jax.jit(
            jax.vmap(
                lambda params, obs, key, step: act_one(params, obs, jax.random.fold_in(key, step)),
                in_axes=(0, 0, 0, None),
            )
        )

        self.seeds, states, saved = [], [], []
        for i, (config, run, (env, eval_env)) in enumerate(zip(configs, runs, envs)):
            key = jax.random.PRNGKey(config.seed)
            seed = _Seed(
                config,
                Path(run),
                env,
                eval_env,
                SequenceReplay(
                    min(self.lp.replay_capacity, math.ceil(config.steps / repeat)),
                    spec.obs_dim,
                    spec.action_dim,
                    agent.critic.retrace_steps,
                ),
                np.random.default_rng(config.seed),
                jax.random.fold_in(key, 1),
                Progress(),
            )
            state = learner.init(key, spec.obs_dim)
            if resume is not None:  # everything as it was at the checkpoint (the environments too)
                state, seed.act_key, counters, seed.progress, seed.obs = resume[i].restore(
                    state, seed.replay, seed.rng, seed.env, seed.eval_env
                )
                saved.append(counters)
            self.seeds.append(seed)
            states.append(state)
        if len({counters.env_steps for counters in saved}) > 1:
            raise checkpoint.CheckpointError(
                "the seeds' checkpoints were written at different env steps; refusing to resume them together"
            )
        self.state = stack_seeds(states, jax.numpy)  # every leaf [S, ...]
        # The step counters, one set for all seeds: the first seed's checkpoint's when resuming.
        self.counters = saved[0] if saved else Counters(next_checkpoint=self.first.checkpoint_every)
        # The actor's parameters [S, ...]: a copy of the state's actor_policy, with its actor_critic
        # under behaviour "critic" (every learner call donates the state), on the actor's device.
        # With learner.actor_lag 1 the actor steps the environments with them while the next call
        # runs, and that call's metrics are fetched (and checked) only when needed (``pending``).
        self.to_actor = actor_copier()
        self.behaviour = agent.behaviour
        self.acting, self.pending = self.actor_params(self.state.actor_policy, self.state.actor_critic), None
        self.act_keys = self.to_actor(stack_seeds([seed.act_key for seed in self.seeds], jax.numpy))  # [S, 2]
        self.group_run = self.seeds[0].run if len(self.seeds) == 1 else self.seeds[0].run.parent
        self.call_period = self.lp.steps_per_update * self.lp.updates_per_call  # agent steps between learner calls
        self.start = time.time() - self.counters.elapsed_s

    def open(self, resource):
        """``resource`` (an environment, a metrics writer), closed when the run ends."""
        self.opened.callback(resource.close)
        return resource

    def run(self, progress: bool) -> list[list[dict]]:
        first, counters = self.first, self.counters
        bar = tqdm(
            total=first.steps, initial=counters.env_steps, unit="env step", disable=not progress, dynamic_ncols=True
        )
        stop = StopOnSignal(counters, checkpoint.resume_command(self.group_run))
        with stop, bar, self.storage_errors(), self.env_faults():
            self.open_folders()
            while True:
                if all(seed.capturable for seed in self.seeds):
                    self.checkpoint_if_due(stop)
                self.reset_episodes()
                self.evaluate_if_due()
                if counters.env_steps >= first.steps:
                    break
                self.act()
                self.learn_if_due()
                bar.update(first.action_repeat)
                if counters.agent_steps % 250 == 0:  # the bar's own rate is the env steps/s
                    bar.set_postfix(ret=self.recent_returns(), refresh=False)
            self.finish()
        return [seed.progress.rows for seed in self.seeds]

    # The loop's phases, in the order they run.

    def open_folders(self):
        """The first writes, once a signal checkpoints instead of killing the run: a new run's config
        and metrics file, or a resumed run's metrics cut back to its checkpoint's rows and the code
        it resumes on noted in its config."""
        code = run_dir.code_version() if self.resume is not None else None
        for seed in self.seeds:
            if self.resume is None:
                seed.run.mkdir(parents=True, exist_ok=True)
                run_dir.clear(seed.run)
                run_dir.write_config(seed.run, seed.config, self.spec)
            else:
                run_dir.record_resume(seed.run, self.counters.env_steps, code)
            loggers = open_loggers(seed.config.log, seed.run, seed.config)  # after the clear: they write files
            rows = seed.progress.rows if self.resume is not None else None
            seed.writer = self.open(run_dir.MetricsWriter(seed.run / run_dir.METRICS, rows, loggers))
        if cap_note(self.first, self.spec):
            print(cap_note(self.first, self.spec))
        if self.resume is not None and not getattr(self.seeds[0].env, "exact_resume", True):
            print(
                f"hmp: note: {self.spec.name} does not let its random state be captured; the run continues from "
                "its checkpoint, but not bit-for-bit as the uninterrupted run would have",
                file=sys.stderr,
            )

    def checkpoint_if_due(self, stop):
        """Called where every seed can be captured exactly (hmp/checkpoint.py): between episodes,
        where the environments' state is their random generators alone, or at any step for an
        environment that captures its episode under way (ANYmal). With several seeds on a task
        whose episodes end early at different steps, the first alone would be rare. A SIGINT or
        SIGTERM that came since the last such moment checkpoints and stops here."""
        counters, every = self.counters, self.first.checkpoint_every
        due = counters.env_steps >= counters.next_checkpoint
        if due:
            counters.next_checkpoint = (counters.env_steps // every + 1) * every
        if due or stop.signum:
            with self.timer("learner"):
                self.fetch_metrics()
            with self.timer("checkpoint"):
                self.save_checkpoints()
        if stop.signum and counters.env_steps >= self.first.steps:  # the steps are done: evaluate and finish instead
            stop.finishing()
        elif stop.signum:
            raise stop.interrupted()

    def reset_episodes(self):
        for seed in self.seeds:
            if seed.obs is None:
                with self.timer("environment"):
                    seed.obs = seed.env.reset()
                if not np.isfinite(seed.obs).all():
                    raise self.non_finite(f"observation from the environment's reset{self.where(seed)}")

    def evaluate_if_due(self):
        """Every ``eval_every`` env steps from 0, and at the end, so that the last row is the final policy's."""
        counters, rows = self.counters, self.seeds[0].progress.rows
        due = counters.env_steps >= counters.next_eval
        final = counters.env_steps >= self.first.steps and not (rows and rows[-1]["env_steps"] == counters.env_steps)
        if not (due or final):
            return
        with self.timer("learner"):
            self.fetch_metrics()
        with self.timer("evaluation"):
            self.evaluate()
        if due:
            counters.next_eval += self.first.eval_every

    def evaluate(self):
        """One row per seed: the target policy's deterministic and stochastic returns, usage, and
        the latest learner metrics."""
        first, env_steps, components = self.first, self.counters.env_steps, self.mixture.num_components
        for i, seed in enumerate(self.seeds):
            params = seed_slice(self.state.target_policy, i)
            cap = episode_cap(first, self.spec)
            acting = acting_params(first.eval_action, params, seed_slice(self.state.target_critic, i))
            result = run_episodes(
                seed.eval_env, self.deterministic, acting, first.eval_episodes, components, max_steps=cap
            )
            # The stochastic return: its own key stream per seed and evaluation, so resumes repeat it.
            key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed.config.seed), 2), env_steps)
            stochastic = run_episodes(seed.eval_env, self.sampled, params, first.eval_episodes, components, key, cap)
            row = {
                "env_steps": env_steps,
                "eval_return": result.mean,
                "eval_return_std": result.std,
                "eval_return_sample": stochastic.mean,
                "eval_return_sample_std": stochastic.std,
                "eval_length": result.mean_length,
                "eval_length_sample": stochastic.mean_length,
                **({"eval_success": result.success} if result.success is not None else {}),
                **{f"eval_info/{name}": value for name, value in result.info.items()},
                **{f"eval_usage_{c}": u for c, u in enumerate(result.usage)},
                "train_return": seed.progress.recent_return,
                "updates": int(self.state.updates[i]),
                "wall_time_s": time.time() - self.start,
                **seed.progress.train_metrics,
            }
            seed.progress.rows.append(row)
            seed.writer.write(row)
            run_dir.plot_curve(
                seed.run, seed.progress.rows, f"{seed.config.preset} on {seed.config.env} (seed {seed.config.seed})"
            )

    def act(self):
        """One agent step of every seed: the actor's call, the environments' steps, the replay."""
        counters = self.counters
        observations = np.stack([seed.obs for seed in self.seeds])  # [S, O]
        with self.timer("acting"):
            actions, log_probs, _ = jax.device_get(
                self.act_call(self.acting, observations, self.act_keys, counters.agent_steps)
            )
        for seed, action, log_prob in zip(self.seeds, actions, log_probs):
            if not np.isfinite(action).all():  # e.g. a head's parameters overflowed: stop before acting
                raise self.non_finite(f"action from the policy at agent step {counters.agent_steps}{self.where(seed)}")
            with self.timer("environment"):
                step = seed.env.step(action)
            if not math.isfinite(step.reward):  # stop before it enters the replay
                raise self.non_finite(f"reward from the environment{self.where(seed)}")
            if not np.isfinite(step.obs).all():
                raise self.non_finite(f"observation from the environment{self.where(seed)}")
            seed.replay.add(
                obs=seed.obs,
                action=action,
                reward=step.reward,
                discount=0.0 if step.terminated else 1.0,
                end=float(step.terminated or step.truncated),
                next_obs=step.obs,
                behaviour_log_prob=float(log_prob),
            )
            progress = seed.progress
            progress.episode_return += step.reward
            if step.terminated or step.truncated:
                progress.recent_return, progress.episode_return, seed.obs = progress.episode_return, 0.0, None
            else:
                seed.obs = step.obs
        counters.agent_steps += 1
        counters.env_steps += self.first.action_repeat

    def learn_if_due(self):
        """Every ``call_period`` agent steps once the replay holds ``min_replay``: one learner call
        of ``updates_per_call`` scanned updates for all seeds."""
        lp = self.lp
        if self.counters.agent_steps < lp.min_replay or self.counters.agent_steps % self.call_period:
            return
        with self.timer("replay sampling"):
            batches = stack_seeds(
                [seed.replay.sample(seed.rng, lp.batch_size, lp.updates_per_call) for seed in self.seeds]
            )  # {field: [S, K, T, B, ...]}
        with self.timer("learner"):  # waiting for the previous call, then starting this one
            self.fetch_metrics()
            if lp.actor_lag:  # the actor runs this call's starting point while the call runs
                self.acting = self.actor_params(self.state.target_policy, self.state.target_critic)
            self.state, self.pending = self.learner_step(self.state, batches)
            if not lp.actor_lag:  # wait for it and act with its result
                self.fetch_metrics()
                self.acting = self.actor_params(self.state.actor_policy, self.state.actor_critic)

    def finish(self):
        self.fetch_metrics()
        for i, seed in enumerate(self.seeds):
            run_dir.save_params(
                seed.run, seed_slice(self.state.target_policy, i), seed_slice(self.state.target_critic, i)
            )
        with self.timer("checkpoint"):
            self.save_checkpoints(finished=True)  # after the parameters: a finished checkpoint means they are there
        for seed in self.seeds:  # last: the mark says that everything above is written
            run_dir.mark_finished(seed.run, self.counters.env_steps)

    # What the phases share.

    def actor_params(self, policy, critic):
        """A copy on the actor's device of what the behaviour acts with (hmp.actor.acting_params):
        the policy's parameters [S, ...], with the critic's under behaviour "critic"."""
        return self.to_actor(acting_params(self.behaviour, policy, critic))

    def fetch_metrics(self):
        """Wait for the learner call in flight, if any, and check its metrics before its parameters act."""
        if self.pending is None:
            return
        metrics, self.pending = jax.device_get(self.pending), None
        for i, seed in enumerate(self.seeds):
            seed.progress.train_metrics = _scalar_metrics(seed_slice(metrics, i))
            bad = [k for k, v in seed.progress.train_metrics.items() if not np.isfinite(v)]
            if bad:
                raise self.non_finite(
                    f"{', '.join(bad)} at learner update {int(self.state.updates[i])}{self.where(seed)}"
                )

    def save_checkpoints(self, finished: bool = False):
        counters, trees = self.counters, []
        counters.elapsed_s = time.time() - self.start
        for i, seed in enumerate(self.seeds):
            state = jax.device_get(seed_slice(self.state, i))
            bad = checkpoint.non_finite_leaf(state)
            if bad is not None:  # never a checkpoint of a broken state: the last ones stay
                raise self.non_finite(f"learner state {bad} at learner update {int(state.updates)}{self.where(seed)}")
            trees.append(
                checkpoint.capture(
                    seed.config,
                    state,
                    seed.act_key,
                    seed.replay,
                    seed.rng,
                    seed.env,
                    seed.eval_env,
                    counters,
                    seed.progress,
                    seed.obs,
                    finished,
                )
            )
        # All captured first: a NaN in one seed writes none. Several seeds are written as one group.
        checkpoint.save_all([seed.run for seed in self.seeds], trees)
        counters.saved_at = counters.env_steps

    def recent_returns(self) -> str:
        """The last training episode's return of each seed, "-" before its first episode ends."""
        return "/".join(f"{r:.0f}" if math.isfinite(r := seed.progress.recent_return) else "-" for seed in self.seeds)

    def where(self, seed: _Seed) -> str:
        return f" in seed {seed.config.seed}" if len(self.seeds) > 1 else ""

    def non_finite(self, what: str) -> NonFiniteError:
        counters = self.counters
        kept = (
            f"the last good checkpoint (env step {counters.saved_at}) is kept in {self.group_run}"
            if counters.saved_at is not None
            else f"no checkpoint was written yet; metrics so far are in {self.group_run}"
        )
        return NonFiniteError(f"non-finite {what} (env step {counters.env_steps}); {kept}")

    def kept(self, once: str = "") -> str:
        """What is kept of the run and how to go on, ``once`` the cause is fixed."""
        if self.counters.saved_at is None:
            return f"no checkpoint was written yet; {once}start again with --overwrite"
        return (
            f"the checkpoint at env step {self.counters.saved_at} is kept; {once}continue with: "
            f"{checkpoint.resume_command(self.group_run)}"
        )

    @contextlib.contextmanager
    def storage_errors(self):
        """A filesystem error (no space, read-only, ...) as one line: the file, what is kept, how to go on."""
        try:
            yield
        except OSError as error:
            raise ValueError(f"cannot write {error.filename}: {error.strerror}; {self.kept()}") from None

    @contextlib.contextmanager
    def env_faults(self):
        """An environment's fault (envs.base.EnvFault: it raised, or returned an observation of another
        shape, a reward that is not a number) as one line: which environment, call and env step, the
        exception, what is kept and how to go on once it is fixed."""
        try:
            yield
        except EnvFault as error:
            kept = self.kept("once it is fixed, ")
            raise EnvFault(f"{error} at env step {self.counters.env_steps}; {kept}") from None
