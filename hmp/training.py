"""``hmp.train``: train an agent from Python, the way ``hmp train`` does (the command line calls it).

    import hmp
    run = hmp.train("dmc:cartpole-swingup", preset="hmp-nc", steps=20_000, out="runs/x", seed=0,
                    **{"critic.learning_rate": 1e-4})
    run.folder, run.rows[-1]["eval_return"], run.policy(observation)

One path for both. The config is resolved (``resolve``: a config file or RunConfig, the preset or a
mixture, the named arguments, then the overrides) and validated in one pass, the environment is
made once to check it, and the memory the run needs is checked. Then the out folder is checked (it
must not hold another run, unless ``overwrite``), locked against a second writer
(run_dir.locked), and the loop trains (hmp/loop.py). ``resume=FOLDER`` continues a run, or a
``seeds`` group, from its checkpoints with its saved config, exactly as it would have gone on.

Bad input raises ValueError with one line, before anything is written. A run that stops raises
loop.NonFiniteError (a NaN or Inf), signals.Interrupted (SIGINT or SIGTERM, after a checkpoint)
or envs.EnvFault (the environment's own code failed), each saying what is kept.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import functools
import inspect
import json
import numbers
import re
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

from hmp import budget, checkpoint, loop, presets, run_dir
from hmp.config import MAX_SEED, HeadConfig, RunConfig, from_dict, from_saved
from hmp.envs import make_env, register
from hmp.loggers import check_installed
from hmp.overrides import from_keywords, parse_items, set_paths
from hmp.signals import signals_while_starting

# The name a factory or an environment instance is registered under (hmp.envs.register): its own.
ENV_PREFIX = "python:"


@dataclasses.dataclass(frozen=True, eq=False)
class Run:
    """A trained run: its folder, its config and its metrics rows (one per evaluation, as in its
    metrics.csv: ``env_steps``, ``eval_return``, ...)."""

    folder: Path
    config: RunConfig
    rows: list[dict]

    @functools.cached_property
    def policy(self):
        """The run's final policy, numpy in and out: ``hmp.load_policy(run.folder)``."""
        from hmp.policy import load_policy

        return load_policy(self.folder)


def train(
    env=None,
    preset: str | None = None,
    *,
    steps: int | None = None,
    out=None,
    seed: int | None = None,
    seeds: Iterable[int] | None = None,
    config=None,
    mixture: Sequence | None = None,
    log: Sequence[str] | None = None,
    sets: Sequence[str] = (),
    overwrite: bool = False,
    resume=None,
    progress: bool = True,
    **overrides,
) -> Run | list[Run]:
    """Train an agent into a run folder; what ``hmp train`` does with the same flags.

    Args:
        env: a registered name (``"dmc:cartpole-swingup"``, the default; ``hmp envs`` lists them), a
            Gymnasium environment instance (hmp trains and evaluates on deep copies of it), or a
            factory: ``factory(seed)``, or ``factory()`` where it takes no argument, returning a
            Gymnasium env, a dm_env environment or an hmp Env. An instance or factory is registered
            as ``python:<its class or function name>``, the name the run's config.json keeps.
        preset: a named mixture (``hmp presets``; default ``hmp-nkcd``, or ``config``'s agent).
        steps: environment steps, action repeat included (default 100000).
        out: the run folder (default ``runs/<env>-<preset>-seed<seed>-<time>``); with ``seeds``
            the folder of the seeds' run folders, ``<out>/seed_<s>``.
        seed: the run's seed (default 0).
        seeds: several seeds trained together, vectorised in this process (at most loop.MAX_SEEDS).
        config: a RunConfig, or the path of a JSON config (a run's config.json, ``hmp train
            --print-config`` output) to start from; the other arguments apply on top.
        mixture: components instead of the preset's: HeadConfigs or ``--mixture`` strings
            (``"gaussian:sigma_ini=0.3"``).
        log: sinks beside metrics.csv: ``"tensorboard"``, ``"wandb"``.
        sets: ``--set`` items as text (``"critic.learning_rate=1e-4"``), applied before ``overrides``.
        overwrite: start again in an ``out`` folder that holds a run.
        resume: a run folder (or a ``seeds`` group's folder) to continue from its checkpoint, with
            its saved config: give no other argument but ``progress``, and ``env`` where the run
            trained on an instance or factory (it is registered again under the saved name).
        progress: show a progress bar.
        **overrides: any config field by its ``--set`` path, ``**{"critic.learning_rate": 1e-4}``,
            or nested, ``critic={"learning_rate": 1e-4}``; ``profile="paper"`` (overrides.PROFILES).

    Returns:
        The Run, or a list of Runs, one per seed, where ``seeds`` is given or ``resume`` names a
        group's folder.

    Raises:
        ValueError: bad input (one line, nothing written); loop.NonFiniteError, signals.Interrupted,
        envs.EnvFault: the run stopped (see the module docstring).
    """
    if resume is not None:
        named = {
            "env": env if isinstance(env, str) else None,
            "preset": preset,
            "steps": steps,
            "out": out,
            "seed": seed,
            "seeds": seeds,
            "config": config,
            "mixture": mixture,
            "log": log,
            "sets": sets or None,
            "overwrite": overwrite or None,
        }
        given = [name for name, value in {**named, **overrides}.items() if value is not None]
        if given:
            raise ValueError(f"resume continues a run with its saved config; drop {', '.join(given)}")
        with signals_while_starting():  # until the loop's own handler (signals.StopOnSignal)
            return _resume(Path(resume), env, progress)
    seeds = None if seeds is None else _check_seeds(seeds)
    with signals_while_starting():
        resolved = resolve(
            env,
            preset,
            steps=steps,
            out=out,
            seed=seed,
            seeds=seeds,
            config=config,
            mixture=mixture,
            log=log,
            sets=sets,
            **overrides,
        )
        return _train_new(resolved, seeds, overwrite, progress)


def resolve(
    env=None,
    preset: str | None = None,
    *,
    steps: int | None = None,
    out=None,
    seed: int | None = None,
    seeds: Iterable[int] | None = None,
    config=None,
    mixture: Sequence | None = None,
    log: Sequence[str] | None = None,
    sets: Sequence[str] = (),
    **overrides,
) -> RunConfig:
    """The validated RunConfig ``train`` runs with these arguments (with ``seeds``: the config they
    share, its seed aside), in the order docs/CONFIG.md gives; ValueError for bad input. Makes the
    environment once (an unknown name fails here) and checks that the run fits this machine."""
    if seed is not None and seeds is not None:
        raise ValueError("give seed or seeds, not both")
    if seeds is not None:
        seeds = _check_seeds(seeds)
    base = _read_config(config) if isinstance(config, (str, Path)) else config or RunConfig()
    agent = base.agent
    if preset is not None or config is None:
        agent = presets.preset(preset or RunConfig.preset)
        base = dataclasses.replace(base, preset=preset or RunConfig.preset)
    if mixture:
        heads = tuple(h if isinstance(h, HeadConfig) else presets.parse_mixture([h])[0] for h in mixture)
        agent, base = dataclasses.replace(agent, components=heads), dataclasses.replace(base, preset="custom")
    named = {
        "env": _env_name(env),
        "seed": seed,
        "steps": steps,
        "out": None if out is None else str(out),
        "log": None if log is None else list(log),
    }
    pairs = [(key, value) for key, value in named.items() if value is not None]
    pairs += parse_items(sets) + from_keywords(overrides)
    resolved = set_paths(dataclasses.replace(base, agent=agent), pairs)
    resolved.validate()
    check_installed(resolved.log)
    made = make_env(resolved.env, resolved.seed)  # unknown names fail here, before any file is written
    made.close()
    budget.check(resolved, made.spec.obs_dim, made.spec.action_dim, len(seeds or [resolved.seed]))
    return resolved


def resumed_config(folder) -> RunConfig:
    """The config ``train(resume=folder)`` continues with, after the same checks (``hmp train
    --resume RUN --print-config``)."""
    with _resumable(Path(folder)) as (_, configs, _):
        return configs[0]


# ----- a new run -----------------------------------------------------------------------------------


def _train_new(config: RunConfig, seeds: list[int] | None, overwrite: bool, progress: bool) -> Run | list[Run]:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    name = f"runs/{run_dir.slug(config.env)}-{run_dir.slug(config.preset)}"
    if seeds is None:
        group, runs = None, [Path(config.out or f"{name}-seed{config.seed}-{stamp}")]
        configs = [config]
    else:
        group = Path(config.out or f"{name}-seeds{_seeds_label(seeds)}-{stamp}")
        runs = [run_dir.seed_run(group, s) for s in seeds]
        configs = [dataclasses.replace(config, seed=s, out=str(run)) for s, run in zip(seeds, runs)]
        loop.check_group(configs)
    stale = _check_out(runs, group, overwrite)
    with run_dir.locked(runs):
        for folder in stale:  # overwrite: the other runs in the folder go, so that none is taken for the new one's
            run_dir.remove_run(folder)
        if group is None:
            (runs[0] / run_dir.GROUP_MANIFEST).unlink(missing_ok=True)
        trained = _train_locked(configs, runs, progress)
    return trained if group is not None else trained[0]


def _check_seeds(seeds: Iterable[int]) -> list[int]:
    """``seeds`` as a list: at most loop.MAX_SEEDS (counted first where it has a length), distinct
    integers in [0, MAX_SEED], at least one; ValueError otherwise."""
    if hasattr(seeds, "__len__"):
        loop.check_seed_count(len(seeds))
    seeds = list(seeds)
    loop.check_seed_count(len(seeds))
    if not all(isinstance(s, numbers.Integral) and not isinstance(s, bool) for s in seeds):
        raise ValueError(f"seeds: expected integers, got {seeds}")
    seeds = [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0 or max(seeds) > MAX_SEED:
        raise ValueError(f"seeds: expected distinct integers in [0, {MAX_SEED}], at least one, got {seeds}")
    return seeds


def _seeds_label(seeds: list[int]) -> str:
    """``[0, 1, 2, 9]`` -> ``"0-2,9"``, for a default folder name."""
    parts, start = [], 0
    for i in range(1, len(seeds) + 1):
        if i == len(seeds) or seeds[i] != seeds[i - 1] + 1:
            parts.append(str(seeds[start]) if i - 1 == start else f"{seeds[start]}-{seeds[i - 1]}")
            start = i
    return ",".join(parts)


def _check_out(runs: list[Path], group: Path | None, overwrite: bool) -> list[Path]:
    """Refuse (ValueError) an out folder that is a file, is in use, or holds another run or seeds
    group (unless ``overwrite``). ``group``: the seeds' folder of ``runs``, None for a single run.
    Returns the stale runs ``overwrite`` removes: a group's seed folders under a single run's
    folder, a single run in a group's folder, the seeds of an earlier group that this one does not
    train."""
    if group is None:
        stale = run_dir.seed_folders(runs[0])
    else:
        stale = [group] * run_dir.holds_run(group) + [run for run in run_dir.seed_folders(group) if run not in runs]
    for folder in runs + stale:
        if folder.exists() and not folder.is_dir():
            raise ValueError(f"--out {folder} is a file, not a folder")
        holder = run_dir.lock_holder(folder)
        if holder is not None:
            raise run_dir.in_use(folder, holder)
    if overwrite:
        return stale
    where = runs[0] if group is None else group
    if group is not None and run_dir.holds_run(group):
        raise _holds(group, "already holds a run", [group])
    if any(run_dir.holds_run(run) for run in runs):
        raise _holds(where, "already holds a run", runs if group is not None else runs[:1])
    if run_dir.holds_group(where):
        names = ", ".join(run.name for run in run_dir.group_runs(where)) or "its checkpoint manifest"
        raise _holds(where, f"holds a --seeds group ({names})", run_dir.group_runs(where))
    return stale


def _holds(folder: Path, what: str, runs: list[Path]) -> ValueError:
    """The out ``folder`` holds ``runs``: the one line that says how to go on (a resume only where
    there is a checkpoint to resume from and the runs have not finished)."""
    resumable = any(checkpoint.path(run).is_file() for run in runs) and not all(map(run_dir.finished, runs))
    how = f"continue it with `{checkpoint.resume_command(folder)}` or " if resumable else ""
    return ValueError(f"{folder} {what}; {how}start it again with --overwrite (or give another --out)")


# ----- resuming ------------------------------------------------------------------------------------


def _resume(folder: Path, env, progress: bool) -> Run | list[Run]:
    with _resumable(folder) as (runs, configs, saved):
        group = runs != [folder]
        if env is not None:  # an instance or factory: registered again under the name the run saved
            _env_name(env, configs[0].env)
        if all(s.finished for s in saved):
            print(
                f"{folder} already finished ({saved[0].env_steps} of {configs[0].steps} env steps); nothing to resume"
            )
            finished = [Run(run, c, s.meta["loop"]["rows"]) for run, c, s in zip(runs, configs, saved)]
            return finished if group else finished[0]
        if any(s.finished for s in saved) or len({s.env_steps for s in saved}) != 1:
            behind = [run for run, s in zip(runs, saved) if not s.finished]
            commands = "; ".join(f"`{checkpoint.resume_command(run)}`" for run in behind)
            raise ValueError(
                f"the seeds in {folder} were checkpointed at different env steps; resume the "
                f"unfinished ones one by one: {commands}"
            )
        trained = _train_locked(configs, runs, progress, resume=saved)
    return trained if group else trained[0]


@contextlib.contextmanager
def _resumable(folder: Path):
    """``(runs, configs, checkpoints)`` of the run or seeds group in ``folder``, locked for the
    with-block. Checks, in order (ValueError each): the folder, a group's seed folders, its lock,
    its configs, their checkpoints."""
    if not folder.is_dir():
        raise ValueError(f"no run folder at {folder}")
    group = run_dir.group_runs(folder)
    runs = [folder] if (folder / run_dir.CONFIG).exists() or not run_dir.holds_group(folder) else group
    if runs != [folder]:
        checkpoint.check_group_folders(folder)
    if not runs:
        raise ValueError(f"{folder} holds no run to resume (its seed folders are gone)")
    with run_dir.locked(runs):  # before reading: no other process may be writing the checkpoints
        if len(runs) > 1:  # a seeds group: finish or undo a group checkpoint write cut short
            checkpoint.recover_group(runs)
        configs, saved = [], []
        for run in runs:
            config = run_dir.read_config(run).config
            config.validate()
            checkpoint_ = checkpoint.load(run)
            if checkpoint_.config != config:
                raise ValueError(
                    f"{checkpoint.path(run)} was written with another config than "
                    f"{run / run_dir.CONFIG}; refusing to resume"
                )
            configs.append(config)
            saved.append(checkpoint_)
        yield runs, configs, saved


# ----- what both share -----------------------------------------------------------------------------


def _train_locked(configs: list[RunConfig], runs: list[Path], progress: bool, resume=None) -> list[Run]:
    if loop.never_learns(configs[0]):
        print(f"hmp: note: {loop.never_learns(configs[0])}")
    rows = loop.train_seeds(configs, runs, progress=progress, resume=resume)
    return [Run(run, config, seed_rows) for run, config, seed_rows in zip(runs, configs, rows)]


def _read_config(file) -> RunConfig:
    """The RunConfig of a JSON file: a run folder's config.json, or ``hmp train --print-config``'s output."""
    try:
        data = json.loads(Path(file).read_text())
    except OSError as error:
        raise ValueError(f"--config {file}: {error.strerror}") from None
    except json.JSONDecodeError as error:
        raise ValueError(f"--config {file} is not JSON ({error})") from None
    if isinstance(data, dict) and "run" in data and "env_spec" in data:  # a run folder's config.json
        return from_saved(data["run"])
    return from_dict(RunConfig, data)


def _env_name(env, name: str | None = None) -> str | None:
    """The environment name for ``env``: a string is one; an instance or a factory is registered
    (hmp.envs.register) under ``name``, or ENV_PREFIX and its class or function name."""
    if env is None or isinstance(env, str):
        return env
    if callable(env):
        make, label = _factory(env), getattr(env, "__name__", type(env).__name__)
    else:
        label = type(getattr(env, "unwrapped", env)).__name__
        try:
            copy.deepcopy(env)
        except Exception as error:  # noqa: BLE001 (any failure to copy: the user passes a factory instead)
            raise ValueError(
                f"cannot copy the environment {label} ({type(error).__name__}: {error}); pass a "
                "factory instead: hmp.train(lambda seed: make_my_env(seed), ...)"
            ) from None

        def make(seed):
            return copy.deepcopy(env)

    name = name or ENV_PREFIX + (re.sub(r"\W", "", label) or "env")
    register(name, make)
    return name


def _factory(make: Callable) -> Callable[[int], object]:
    """``make`` as a ``factory(seed)``: called with the seed, or without it where it takes no argument."""
    try:
        parameters = inspect.signature(make).parameters.values()
    except (TypeError, ValueError):  # no signature to read (some builtins): assume it takes the seed
        return make
    positional = (
        inspect.Parameter.POSITIONAL_ONLY,
        inspect.Parameter.POSITIONAL_OR_KEYWORD,
        inspect.Parameter.VAR_POSITIONAL,
    )
    if any(p.kind in positional for p in parameters):
        return make
    return lambda seed: make()
