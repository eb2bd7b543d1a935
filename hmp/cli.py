"""Command line: ``hmp train``, ``hmp eval``, ``hmp envs``, ``hmp presets``.

Bad input (unknown environment, preset or config key, invalid head parameters, an --out folder
holding another run, a missing or corrupt checkpoint to resume) prints one line on stderr and
exits with status 2 before anything is written. A NaN or Inf during training exits with status 3,
a run stopped by SIGINT / SIGTERM with 128 + the signal number, after writing a checkpoint.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

USAGE_ERROR, NON_FINITE = 2, 3


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line instead of usage + message
        raise _UsageError(f"{self.prog}: {message}")


class _UsageError(Exception):
    pass


def _build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="hmp", description="Hyperparameter Mixture Policies: train and evaluate agents.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    train = sub.add_parser("train", help="train an agent and write a run folder")
    # No defaults here (RunConfig's apply), so that --resume can tell which flags were given.
    train.add_argument("--env", help="family:name, see `hmp envs` (default dmc:cartpole-swingup)")
    train.add_argument("--preset", help="mpo, rhpo, hmp-nc, hmp-nkcd (see `hmp presets`; default hmp-nkcd)")
    train.add_argument("--mixture", nargs="+", metavar="KIND[:key=value,...]",
                       help="compose the mixture instead of the preset's, e.g. gaussian:sigma_ini=0.3 "
                            "categorical:n_bins=2,learning_rate=1e-3")
    train.add_argument("--seed", type=int, help="default 0")
    train.add_argument("--steps", type=int, help="environment steps, action repeat included (default 100000)")
    train.add_argument("--out", help="run folder (default runs/<env>-<preset>-seed<seed>-<time>)")
    train.add_argument("--overwrite", action="store_true", help="start again in an --out folder that holds a run")
    train.add_argument("--resume", metavar="RUN", help="continue the run in folder RUN from its checkpoint, "
                                                       "with its saved config")
    train.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                       help="override any config field, e.g. --set critic.learning_rate=1e-4 "
                            "--set components.0.sigma_ini=0.5 (see docs/CONFIG.md)")
    train.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    train.add_argument("--no-progress", action="store_true")

    ev = sub.add_parser("eval", help="evaluate a run folder's saved policy")
    ev.add_argument("run", help="run folder written by `hmp train`")
    ev.add_argument("--episodes", type=int, default=10)
    ev.add_argument("--seed", type=int, default=12345)

    envs = sub.add_parser("envs", help="list environment names")
    envs.add_argument("family", nargs="?", help="only this family")
    sub.add_parser("presets", help="list presets and their components")
    return parser


def _resolve_train_config(args):
    from hmp.config import RunConfig, apply_overrides, parse_mixture, preset
    from hmp.envs import make_env
    given = {k: v for k, v in (("env", args.env), ("preset", args.preset), ("seed", args.seed),
                                ("steps", args.steps)) if v is not None}
    agent = preset(given.get("preset", RunConfig.preset))
    if args.mixture:
        agent = dataclasses.replace(agent, components=parse_mixture(args.mixture))
        given["preset"] = "custom"
    config = RunConfig(**given, agent=agent, out=args.out)
    config = apply_overrides(config, args.overrides)
    config.validate()
    make_env(config.env, config.seed).close()  # unknown names fail here, before any file is written
    return config


def _print_config(config) -> int:
    import json
    from hmp.config import to_dict
    print(json.dumps(to_dict(config), indent=2))
    return 0


def _train(args) -> int:
    if args.resume is not None:
        return _resume(args)
    config = _resolve_train_config(args)
    if args.print_config:
        return _print_config(config)
    from hmp import run_dir
    stamp = time.strftime("%Y%m%d-%H%M%S")
    run = Path(config.out or f"runs/{config.env.replace(':', '-')}-{config.preset}-seed{config.seed}-{stamp}")
    if run.exists() and not run.is_dir():
        raise ValueError(f"--out {run} is a file, not a folder")
    if run_dir.holds_run(run) and not args.overwrite:
        raise ValueError(f"{run} already holds a run; continue it with `hmp train --resume {run}` "
                         "or start it again with --overwrite")
    return _run_training(config, run, args)


def _resume(args) -> int:
    """Checks, in order: no conflicting flags, the folder, its config, its checkpoint (exit 2 each)."""
    from hmp import checkpoint, run_dir
    flags = {"--env": args.env, "--preset": args.preset, "--mixture": args.mixture, "--seed": args.seed,
             "--steps": args.steps, "--out": args.out, "--set": args.overrides or None,
             "--overwrite": args.overwrite or None}
    conflicting = [flag for flag, value in flags.items() if value is not None]
    if conflicting:
        raise ValueError(f"--resume continues a run with its saved config; drop {', '.join(conflicting)}")
    run = Path(args.resume)
    if not run.is_dir():
        raise ValueError(f"no run folder at {run}")
    config, _ = run_dir.read_config(run)
    saved = checkpoint.load(run)
    if saved.config != config:
        raise ValueError(f"{checkpoint.path(run)} was written with another config than {run / run_dir.CONFIG}; "
                         "refusing to resume")
    if args.print_config:
        return _print_config(config)
    if saved.finished:
        print(f"{run} already finished ({saved.env_steps} of {config.steps} env steps); nothing to resume")
        return 0
    return _run_training(config, run, args, resume=saved)


def _run_training(config, run: Path, args, resume=None) -> int:
    from hmp.checkpoint import Interrupted, NonFiniteError
    from hmp.train import train
    try:
        rows = train(config, run, progress=not args.no_progress, resume=resume)
    except NonFiniteError as error:
        print(f"hmp: error: {error}", file=sys.stderr)
        return NON_FINITE
    except Interrupted as stop:
        print(f"hmp: {stop}", file=sys.stderr)
        return stop.status
    best = max(rows, key=lambda r: r["eval_return"])
    print(f"run folder: {run}")
    print(f"final eval return {rows[-1]['eval_return']:.1f} at {rows[-1]['env_steps']} env steps; "
          f"best {best['eval_return']:.1f} at {best['env_steps']}; wall {rows[-1]['wall_time_s']:.0f} s")
    return 0


def _eval(args) -> int:
    import jax
    import numpy as np
    from hmp import run_dir
    from hmp.actor import Actor
    from hmp.envs import make_env
    from hmp.evaluate import run_episodes
    from hmp.networks import build_networks
    if args.episodes < 1:
        raise ValueError("--episodes must be >= 1")
    run = Path(args.run)
    config, _ = run_dir.read_config(run)
    params = run_dir.load_params(run)["policy"]
    env = make_env(config.env, args.seed, config.action_repeat)
    mixture, policy_net, _ = build_networks(config.agent, env.spec.action_dim)
    greedy = Actor(mixture, policy_net).make_greedy()
    result = run_episodes(env, greedy, jax.tree.map(np.asarray, params), args.episodes, mixture.num_components)
    print(f"{config.env} {config.preset}: return {result.mean:.1f} +- {result.std:.1f} over {args.episodes} episodes "
          f"(deterministic: the mixture's expected action)")
    if result.success is not None:
        print(f"success rate {result.success:.2f}")
    for i, (head, usage) in enumerate(zip(config.agent.components, result.usage)):
        print(f"  component {i} ({head.kind}): most probable on {100 * usage:.1f}% of steps")
    return 0


def _envs(args) -> int:
    from hmp.envs import FAMILIES, list_envs
    if args.family and args.family not in FAMILIES:
        raise ValueError(f"unknown environment family {args.family!r}; choose from {', '.join(FAMILIES)}")
    print("\n".join(list_envs(args.family)))
    return 0


def _presets(args) -> int:
    from hmp.config import PRESETS
    for name, heads in PRESETS.items():
        parts = [f"{h.kind}(sigma_ini={h.sigma_ini})" if h.kind == "gaussian" else
                 f"{h.kind}(c_ini={h.c_ini})" if h.kind == "kumaraswamy" else f"{h.kind}(n_bins={h.n_bins})"
                 for h in heads]
        print(f"{name:10} {' + '.join(parts)}")
    return 0


def main(argv: list[str] | None = None) -> int:
    commands = {"train": _train, "eval": _eval, "envs": _envs, "presets": _presets}
    try:
        args = _build_parser().parse_args(argv)
        return commands[args.command](args)
    except (_UsageError, ValueError) as error:
        print(f"hmp: error: {error}", file=sys.stderr)
        return USAGE_ERROR
    except KeyboardInterrupt:  # outside training (which checkpoints first), e.g. while compiling
        print("hmp: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
