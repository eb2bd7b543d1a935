"""Command line: ``hmp train``, ``hmp eval``, ``hmp export``, ``hmp sweep``, ``hmp report``, ``hmp restore``,
``hmp envs``, ``hmp presets``, ``hmp experiments``.

Bad input (unknown environment, preset or config key, a value outside its field's range, invalid
head parameters, an --out folder holding another run or locked by another process, a missing or
corrupt checkpoint or parameters file) prints one line on stderr and exits with status 2 before
anything is written; so does a filesystem error (no space, read-only, ...), naming the file and
how to go on. An environment whose own code fails (its reset or step raises, or returns an
observation of another shape or a reward that is not a number) exits with status 1 and one line
naming it, the step and the exception, what is kept and how to resume. A NaN or Inf during
training exits with status 3, a run stopped by SIGINT / SIGTERM with 128 + the signal number,
after writing a checkpoint. Anything else is a bug in hmp: a traceback, and Python's status 1.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shlex
import sys
import traceback
from pathlib import Path

from hmp.envs.base import EnvFault

# Exit statuses besides 0 and 128 + a signal's number (docs/USAGE.md, "Exit status").
FAULT, USAGE_ERROR, NON_FINITE = 1, 2, 3
# The acting rules of `hmp eval --action` (Actor.make_policy), as the output names them.
EVAL_RULES = {
    "mode": "the mode of the most probable component",
    "median": "the per-dimension median of the most probable component",
    "mean": "the mixture's expected action",
    "critic": "the mode of the component whose mode the critic values highest",
    "sample": "a component drawn from the selector, then an action from it",
}
USAGE_VERB = {"sample": "acted", "critic": "chosen by the critic"}  # how `hmp eval` names each component's share


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line instead of usage + message; main adds the "hmp: error:" prefix
        command = self.prog.partition(" ")[2]
        raise _UsageError(f"{command}: {message}" if command else message)


class _UsageError(Exception):
    pass


def _build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="hmp", description="Hyperparameter Mixture Policies: train and evaluate agents.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    train = sub.add_parser("train", help="train an agent and write a run folder")
    # No defaults here (RunConfig's apply), so that --resume can tell which flags were given.
    train.add_argument("--env", help="family:name, see `hmp envs` (default dmc:cartpole-swingup)")
    train.add_argument(
        "--preset",
        help="mpo, rhpo, hmp-nc, hmp-nkcd, ddpg, hmp-random[:seed=S,k=K] (see `hmp presets`; default hmp-nkcd)",
    )
    train.add_argument(
        "--mixture",
        nargs="+",
        metavar="KIND[:key=value,...]",
        help="compose the mixture instead of the preset's, e.g. gaussian:sigma_ini=0.3 "
        "categorical:n_bins=2,learning_rate=1e-3",
    )
    train.add_argument(
        "--config",
        metavar="FILE",
        help="start from this config (JSON: a config.json of a run, "
        "or the output of --print-config); the other flags apply on top",
    )
    train.add_argument("--seed", type=int, help="default 0")
    train.add_argument(
        "--seeds",
        metavar="SPEC",
        help="several seeds in one process, vectorised, e.g. 0-4 or 0,3,7; "
        "writes one run folder per seed, <out>/seed_<s>",
    )
    train.add_argument("--steps", type=int, help="environment steps, action repeat included (default 100000)")
    train.add_argument(
        "--out",
        help="run folder (default runs/<env>-<preset>-seed<seed>-<time>); with --seeds "
        "the folder of the seed_<s> run folders",
    )
    train.add_argument("--overwrite", action="store_true", help="start again in an --out folder that holds a run")
    train.add_argument(
        "--resume",
        metavar="RUN",
        help="continue the run in folder RUN from its checkpoint, "
        "with its saved config (a --seeds folder: all its seeds)",
    )
    train.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override any config field, e.g. --set critic.learning_rate=1e-4 "
        "--set components.0.sigma_ini=0.5 (see docs/CONFIG.md)",
    )
    from hmp.loggers import LOGGERS

    train.add_argument(
        "--log",
        nargs="+",
        choices=LOGGERS,
        metavar="SINK",
        help="also log to tensorboard (event files in RUN/tensorboard) and/or wandb (offline unless "
        "WANDB_MODE says otherwise); metrics.csv is always written",
    )
    train.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    train.add_argument("--no-progress", action="store_true")

    ev = sub.add_parser("eval", help="evaluate a run folder's saved policy")
    ev.add_argument("run", help="run folder written by `hmp train`")
    ev.add_argument("--episodes", type=int, default=10)
    ev.add_argument("--seed", type=int, default=12345)
    ev.add_argument(
        "--action",
        choices=tuple(EVAL_RULES),
        help="how the policy acts: mode (of the most probable "
        "component), median (of the same component), mean (the mixture's expected action), critic (the "
        "mode of the component whose mode the run's critic values highest) or sample; default: the run's "
        "eval_action (with --component: mode where that is critic)",
    )
    ev.add_argument(
        "--video",
        metavar="FILE.mp4",
        help="also render the episodes offscreen to a video (MUJOCO_GL=egl "
        "or osmesa), each frame bordered in the colour of the component that acted",
    )
    ev.add_argument("--video-frames", type=int, default=1000, help="render at most this many frames (default 1000)")
    ev.add_argument(
        "--component",
        type=int,
        metavar="I",
        help="act by component I alone (0-based, in the mixture's order), by the same rule, whatever "
        "the selector says: what that component learned inside the mixture",
    )
    ev.add_argument(
        "--zero-action",
        action="store_true",
        help="act with the zero action instead of the policy (a baseline: ANYmal's standing pose)",
    )

    ex = sub.add_parser("export", help="serialise a run's deterministic policy with jax.export (runs with jax alone)")
    ex.add_argument("run", help="run folder written by `hmp train` (finished: it has params.msgpack)")
    ex.add_argument("--out", required=True, help="file to write, e.g. policy.jaxexport (and a .json beside it)")
    ex.add_argument(
        "--action",
        choices=tuple(r for r in EVAL_RULES if r != "sample"),
        help="deterministic rule (default: the run's eval_action)",
    )
    ex.add_argument("--overwrite", action="store_true", help="replace an existing --out file (never a run's own files)")

    from hmp import sweep
    from hmp.analysis import report

    sweep.add_arguments(
        sub.add_parser(
            "sweep",
            help="run a named experiment's grid into one sweep folder (locally or on a Ray cluster; re-run to resume)",
        )
    )
    report.add_arguments(sub.add_parser("report", help="figures and result tables of a sweep or run folder"))
    restore = sub.add_parser(
        "restore",
        help="write a study's record (record.json, from `hmp report STUDY.toml`) "
        "back into a runs folder, where `hmp sweep` then skips its trials",
    )
    restore.add_argument("record", help="a study report's record.json")
    restore.add_argument(
        "folder", help="the runs folder that holds the study's sweep folders (runs already there are kept as they are)"
    )

    envs = sub.add_parser("envs", help="list environment names")
    envs.add_argument("family", nargs="?", help="only this family")
    sub.add_parser("presets", help="list presets and their components")
    sub.add_parser("experiments", help="list the named experiments `hmp sweep` runs")
    return parser


def parse_seeds(spec: str) -> list[int]:
    """``--seeds``: ``"0-4"`` -> [0, 1, 2, 3, 4]; ``"0,3,7"`` -> [0, 3, 7]; ranges and lists combine:
    ``"0-2,9"``. At most loop.MAX_SEEDS seeds, counted before any list is built (``0-10**12`` is
    refused at once)."""
    from hmp.config import MAX_SEED
    from hmp.loop import check_seed_count

    ranges = []
    for part in spec.split(","):
        low, dash, high = part.strip().partition("-")
        try:
            ranges.append((int(low), int(high) if dash else int(low)))
        except ValueError:
            raise ValueError(f"--seeds {spec!r}: expected ranges and numbers like 0-4 or 0,3,7") from None
    check_seed_count(sum(max(0, high - low + 1) for low, high in ranges), f"--seeds {spec!r}")
    seeds = [seed for low, high in ranges for seed in range(low, high + 1)]
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0 or max(seeds) > MAX_SEED:
        raise ValueError(f"--seeds {spec!r}: expected distinct seeds in [0, {MAX_SEED}], at least one")
    return seeds


def _print_config(config) -> int:
    import json

    from hmp.config import to_dict

    print(json.dumps(to_dict(config), indent=2))
    return 0


def _train(args) -> int:
    """``hmp train``: the flags as hmp.train's arguments (hmp/training.py), then a summary per seed."""
    from hmp import training
    from hmp.loop import NonFiniteError
    from hmp.signals import Interrupted

    if args.resume is not None:
        flags = {
            "--env": args.env,
            "--preset": args.preset,
            "--mixture": args.mixture,
            "--seed": args.seed,
            "--seeds": args.seeds,
            "--config": args.config,
            "--steps": args.steps,
            "--out": args.out,
            "--set": args.overrides or None,
            "--overwrite": args.overwrite or None,
            "--log": args.log,
        }
        conflicting = [flag for flag, value in flags.items() if value is not None]
        if conflicting:
            raise ValueError(f"--resume continues a run with its saved config; drop {', '.join(conflicting)}")
        if args.print_config:
            return _print_config(training.resumed_config(args.resume))
        arguments = {"resume": args.resume}
    else:
        if args.seed is not None and args.seeds is not None:
            raise ValueError("give --seed or --seeds, not both")
        arguments = {
            "env": args.env,
            "preset": args.preset,
            "mixture": args.mixture,
            "config": args.config,
            "seed": args.seed,
            "seeds": None if args.seeds is None else parse_seeds(args.seeds),
            "steps": args.steps,
            "out": args.out,
            "log": args.log,
            "sets": args.overrides,
        }
        if args.print_config:
            return _print_config(training.resolve(**arguments))
        arguments["overwrite"] = args.overwrite
    try:
        trained = training.train(progress=not args.no_progress, **arguments)
    except NonFiniteError as error:
        print(f"hmp: error: {error}", file=sys.stderr)
        return NON_FINITE
    except Interrupted as stop:
        print(f"hmp: {stop}", file=sys.stderr)
        return stop.status
    for run in trained if isinstance(trained, list) else [trained]:
        rows = run.rows
        best = max(rows, key=lambda r: r["eval_return"])
        print(f"run folder: {run.folder}")
        print(
            f"  seed {run.config.seed}: final eval return {rows[-1]['eval_return']:.1f} at {rows[-1]['env_steps']} "
            f"env steps; best {best['eval_return']:.1f} at {best['env_steps']}; {rows[-1]['updates']} learner "
            f"updates; wall {rows[-1]['wall_time_s']:.0f} s"
        )
    return 0


def _eval(args) -> int:
    import jax
    import numpy as np

    from hmp.evaluate import cap_note, episode_cap, load_saved, run_episodes

    if args.episodes < 1:
        raise ValueError("--episodes must be >= 1")
    if not 0 <= args.seed < 2**32:  # the environments' seeds are 32-bit
        raise ValueError(f"--seed must be in [0, {2**32 - 1}], got {args.seed}")
    saved = load_saved(Path(args.run), args.seed)
    config, env, mixture, params = saved.config, saved.env, saved.mixture, saved.params
    rule = args.action or config.eval_action
    if args.component is not None and args.action is None and rule == "critic":
        rule = "mode"  # one component acting alone leaves the critic nothing to choose: its mode
    if args.component is not None and args.zero_action:
        raise ValueError("--component and --zero-action exclude each other")
    if rule == "critic" and args.component is not None:
        raise ValueError("--action critic lets the critic choose the component; it excludes --component")
    policy = saved.actor.make_policy(rule, args.component)
    params = params if args.component is not None else saved.acting_params(rule)
    if args.zero_action:
        policy = lambda params, obs, key, t: (np.zeros(env.spec.action_dim, np.float32), 0)  # noqa: E731
    recorder = None
    if args.video:
        from hmp.extras import require
        from hmp.video import Recorder, check_target

        require("imageio_ffmpeg", "video", "--video")  # before any episode runs
        check_target(args.video)
        if args.video_frames < 1:
            raise ValueError("--video-frames must be >= 1")
        recorder = Recorder(env, policy, mixture.num_components, max_frames=args.video_frames)
        env, policy = recorder, recorder.policy
    if cap_note(config, env.spec):
        print(cap_note(config, env.spec))
    result = run_episodes(
        env,
        policy,
        params,
        args.episodes,
        mixture.num_components,
        jax.random.PRNGKey(args.seed),
        episode_cap(config, env.spec),
    )
    if recorder is not None:
        print(f"wrote {args.video} ({recorder.write(args.video)} frames of {recorder.size[0]}x{recorder.size[1]})")
    acting = "the zero action" if args.zero_action else f"action rule {rule}: {EVAL_RULES[rule]}"
    if args.component is not None:
        kind = config.agent.components[args.component].kind
        acting = f"component {args.component} ({kind}) alone, by its {rule}"
    print(
        f"{config.env} {config.preset}: return {result.mean:.1f} +- {result.std:.1f} over {args.episodes} episodes "
        f"({acting})"
    )
    print(f"episode lengths {' '.join(map(str, result.lengths))} (agent steps)")
    if result.success is not None:
        print(f"success rate {result.success:.2f}")
    for name, value in result.info.items():
        print(f"mean {name} {value:.3f} (info, over all steps)")
    if args.zero_action or args.component is not None:
        return 0
    for i, (head, usage) in enumerate(zip(config.agent.components, result.usage)):
        print(f"  component {i} ({head.kind}): {USAGE_VERB.get(rule, 'most probable')} on {100 * usage:.1f}% of steps")
    return 0


def _export(args) -> int:
    from hmp.policy import export

    meta = export(args.run, args.out, args.action, overwrite=args.overwrite)
    print(
        f"wrote {args.out} ({meta['obs_dim']} observation dims -> {meta['action_dim']} action dims in [-1, 1], "
        f"rule {meta['rule']}; sha256 {meta['sha256'][:12]}...) and {args.out}.json"
    )
    return 0


def _envs(args) -> int:
    from hmp.envs import FAMILIES, list_envs

    if args.family and args.family not in FAMILIES:
        raise ValueError(f"unknown environment family {args.family!r}; choose from {', '.join(FAMILIES)}")
    print("\n".join(list_envs(args.family)))
    return 0


def _presets(args) -> int:
    from hmp.presets import PRESET_POLICY_LOSS, PRESETS, RANDOM_PRESET

    shown = {"gaussian": "sigma_ini", "deterministic": "sigma_ini", "kumaraswamy": "c_ini"}
    for name, heads in PRESETS.items():
        parts = [f"{h.kind}({shown.get(h.kind, 'n_bins')}={getattr(h, shown.get(h.kind, 'n_bins'))})" for h in heads]
        loss = PRESET_POLICY_LOSS.get(name, "mpo")
        print(f"{name:10} {' + '.join(parts)}" + ("" if loss == "mpo" else f"  [policy loss {loss}]"))
    print(
        f"{RANDOM_PRESET:10} K random components (kind, initial scale, bins, layers, activation) sampled with "
        f"seed S: {RANDOM_PRESET}:seed=S,k=K (default seed=0,k=10)"
    )
    return 0


def _experiments(args) -> int:
    from hmp import experiments

    print(experiments.describe())
    return 0


def _report(args) -> int:
    if args.folder.endswith(".toml"):  # a study file: several sweeps as figures
        from hmp.analysis import study

        return study.main(args)
    from hmp.analysis import report

    return report.main(args)


def _restore(args) -> int:
    from hmp.analysis.record import restore

    restored, present = restore(args.record, args.folder)
    print(f"restored {restored} finished runs into {args.folder} ({present} already there, kept as they are)")
    return 0


def _sweep(args) -> int:
    from hmp import sweep

    return sweep.main(args)


def _raised_by_hmp(error: BaseException) -> bool:
    """Whether a raise statement of hmp's own code raised ``error``: a check of the input, which
    says what is wrong in its message. A ValueError from inside a library hmp calls is a bug."""
    frames = traceback.extract_tb(error.__traceback__)
    if not frames:
        return True
    package = Path(__file__).resolve().parent
    return Path(frames[-1].filename).resolve().is_relative_to(package) and (
        (frames[-1].line or "").lstrip().startswith("raise")
    )


def _closed_stdout() -> int:
    """The reader of stdout went away (``hmp envs | head``): not an error. Later writes, Python's
    flush at exit included, go to /dev/null (as Python's documentation on SIGPIPE advises)."""
    with contextlib.suppress(OSError, ValueError):  # stdout without a file descriptor (captured)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run one command; returns its exit status: 0, FAULT (an environment's code failed: one line
    naming it), USAGE_ERROR (bad input, one line), NON_FINITE, or 128 + a signal's number. Any
    other exception is a bug in hmp and propagates with its traceback (Python's exit status 1)."""
    commands = {
        "train": _train,
        "eval": _eval,
        "export": _export,
        "sweep": _sweep,
        "report": _report,
        "restore": _restore,
        "envs": _envs,
        "presets": _presets,
        "experiments": _experiments,
    }
    try:
        args = _build_parser().parse_args(argv)
        if args.command in ("train", "sweep"):  # compiled learners kept for the next run (HMP_COMPILE_CACHE)
            from hmp import compile_cache

            compile_cache.enable()
        return commands[args.command](args)
    except EnvFault as error:
        print(f"hmp: error: {error}", file=sys.stderr)
        return FAULT
    except ValueError as error:
        if not _raised_by_hmp(error):
            raise
        print(f"hmp: error: {error}", file=sys.stderr)
        return USAGE_ERROR
    except (_UsageError, FileNotFoundError) as error:  # FileNotFoundError: e.g. no robot model
        print(f"hmp: error: {error}", file=sys.stderr)
        return USAGE_ERROR
    except BrokenPipeError:
        return _closed_stdout()
    except OSError as error:  # outside training (which says what its checkpoint keeps): folders, eval, report, sweep
        command = shlex.join(["hmp", *(sys.argv[1:] if argv is None else argv)])
        what = f"{error.filename}: {error.strerror or error}" if error.filename else str(error)
        print(
            f"hmp: error: {what}; what was written before is kept; once that is fixed, run the command again: "
            f"{command}",
            file=sys.stderr,
        )
        return USAGE_ERROR
    except KeyboardInterrupt:  # outside training (which checkpoints first), e.g. while compiling
        print("hmp: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
