"""hmp-nkcd, hmp's mpo preset and sbx SAC trained side by side on one task, in one run.

    pip install -e ".[bench]"      # sbx-rl: SAC in JAX (stable-baselines3 and torch come with it)
    python benchmarks/side_by_side.py [--env dmc:cartpole-swingup] [--steps 20000] [--rounds 2]
                                      [--sac-repeat 1] [--json benchmarks/results/side_by_side.json]

Every round trains each agent once for --steps environment steps, in turn (A B C A B C ...), so
that the machine's drift spreads over all of them. All three step the same environment (hmp's
adapter of the task; SAC through a gymnasium view of it) and count environment steps, action
repeat included. hmp runs its presets as configured (action repeat 2); SAC runs sbx's defaults
(one gradient step of batch 256 per agent step, MLP 256x256) at --sac-repeat (1: one update per
environment step). Prints, per agent, environment steps/s over the whole run (start-up,
compilation and hmp's step-0 evaluation included) and in steady state (after --warmup env steps),
and the ratios of hmp-nkcd's rates to the others'.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

import hmp.loop
from hmp.config import RunConfig
from hmp.envs import make_env
from hmp.extras import require
from hmp.presets import preset


class Clock:
    """Wraps an hmp environment: the perf_counter time when its step count reaches ``mark`` and at
    its latest step (environment steps, ``repeat`` per call)."""

    def __init__(self, env, mark: int, repeat: int):
        self.env, self.mark, self.repeat = env, mark, repeat
        self.steps, self.marked_at, self.last = 0, None, None

    def step(self, action):
        result = self.env.step(action)
        self.steps += self.repeat
        self.last = time.perf_counter()
        if self.marked_at is None and self.steps >= self.mark:
            self.marked_at = self.last
        return result

    def __getattr__(self, name):  # spec, reset, get_state, set_state, close, ...
        return getattr(self.env, name)


def run_hmp(name: str, env_name: str, steps: int, warmup: int) -> tuple[float, Clock]:
    config = RunConfig(
        env=env_name, preset=name, steps=steps, eval_every=10 * steps, eval_episodes=1, agent=preset(name)
    )
    clocks = []

    def make(env, seed=0, action_repeat=1):  # the first env train() makes is the training env
        made = make_env(env, seed, action_repeat)
        if not clocks:
            clocks.append(Clock(made, warmup, action_repeat))
            return clocks[0]
        return made

    original, hmp.loop.make_env = hmp.loop.make_env, make
    try:
        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            hmp.loop.train_seed(config, Path(tmp) / "run", progress=False)
    finally:
        hmp.loop.make_env = original
    return start, clocks[0]


def run_sac(env_name: str, steps: int, warmup: int, repeat: int, seed: int = 0) -> tuple[float, Clock]:
    import gymnasium as gym  # a core dependency

    sbx = require("sbx", "bench", "the SAC side of this benchmark")

    class View(gym.Env):
        """The hmp environment as a gymnasium.Env, for stable-baselines3."""

        def __init__(self, env):
            spec = env.spec
            self.env = env
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, (spec.obs_dim,), np.float32)
            self.action_space = gym.spaces.Box(-1.0, 1.0, (spec.action_dim,), np.float32)

        def reset(self, *, seed=None, options=None):
            return self.env.reset(), {}

        def step(self, action):
            step = self.env.step(action)
            return step.obs, step.reward, step.terminated, step.truncated, {}

    clock = Clock(make_env(env_name, seed, repeat), warmup, repeat)
    start = time.perf_counter()
    model = sbx.SAC("MlpPolicy", View(clock), seed=seed, verbose=0)
    model.learn(total_timesteps=steps // repeat)
    return start, clock


def rates(start: float, clock: Clock) -> dict:
    return {
        "total_env_steps_per_s": clock.steps / (clock.last - start),
        "steady_env_steps_per_s": (clock.steps - clock.mark) / (clock.last - clock.marked_at),
        "env_steps": clock.steps,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="dmc:cartpole-swingup")
    parser.add_argument("--steps", type=int, default=20_000, help="environment steps per run")
    parser.add_argument("--warmup", type=int, default=4_000, help="env steps before the steady-state clock starts")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--sac-repeat", type=int, default=1, help="SAC's action repeat (1: an update per env step)")
    parser.add_argument("--json", default="benchmarks/results/side_by_side.json")
    args = parser.parse_args()
    require("sbx", "bench", "the SAC side of this benchmark")  # before any run: a missing extra fails at once

    agents = {
        "hmp-nkcd": lambda: run_hmp("hmp-nkcd", args.env, args.steps, args.warmup),
        "hmp mpo": lambda: run_hmp("mpo", args.env, args.steps, args.warmup),
        "sbx SAC": lambda: run_sac(args.env, args.steps, args.warmup, args.sac_repeat),
    }
    runs = {name: [] for name in agents}
    for round_ in range(args.rounds):
        for name, run in agents.items():
            runs[name].append(rates(*run()))
            r = runs[name][-1]
            print(
                f"round {round_ + 1} {name:9}: {r['total_env_steps_per_s']:7.1f} env steps/s total, "
                f"{r['steady_env_steps_per_s']:7.1f} steady",
                flush=True,
            )

    mean = {
        name: {k: statistics.mean(r[k] for r in rs) for k in ("total_env_steps_per_s", "steady_env_steps_per_s")}
        for name, rs in runs.items()
    }
    print(
        f"\nmachine: {platform.node()} {platform.processor() or platform.machine()}; env {args.env}, "
        f"{args.steps} env steps per run, {args.rounds} rounds; SAC action repeat {args.sac_repeat}"
    )
    print(f"{'agent':10} {'total env steps/s':>18} {'steady env steps/s':>19} {'hmp-nkcd / agent (steady)':>26}")
    for name, m in mean.items():
        ratio = mean["hmp-nkcd"]["steady_env_steps_per_s"] / m["steady_env_steps_per_s"]
        print(f"{name:10} {m['total_env_steps_per_s']:18.1f} {m['steady_env_steps_per_s']:19.1f} {ratio:25.2f}x")
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "env": args.env,
                "machine": platform.node(),
                "steps": args.steps,
                "warmup": args.warmup,
                "sac_action_repeat": args.sac_repeat,
                "runs": runs,
                "mean": mean,
            },
            indent=2,
        )
    )
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
