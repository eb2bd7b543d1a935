"""hmp.analysis on a synthetic sweep: known metrics, tiny real networks, short real episodes.

The sweep: two Control Suite tasks x two variants ("mix": gaussian + categorical, "single": one
gaussian) x seeds 0-2, three evaluations each (env steps 0, 1000, 2000) with random returns kept
in RETURNS, so every table number can be recomputed with numpy here.
"""

import argparse
import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
from scipy.stats import trim_mean

from hmp import run_dir
from hmp.analysis.aggregate import aggregate, improvement
from hmp.analysis.curves import curve_stats, plot_curves
from hmp.analysis.episode import EVAL_SEED, record_episodes
from hmp.analysis.report import add_arguments, main, write_report
from hmp.analysis.runs import find_runs, read_metrics
from hmp.analysis.scores import final_returns, known_maxima, normalize
from hmp.analysis.study import write_study
from hmp.analysis.usage import mean_usage
from hmp.config import AgentConfig, CriticConfig, HeadConfig, RunConfig, SelectorConfig
from hmp.envs import EnvSpec, make_env
from hmp.networks import build_networks

TASKS = ("dmc:cartpole-swingup", "dmc:cartpole-balance")
SPEC = dict(obs_dim=5, action_dim=1, episode_steps=1000)  # both cartpole tasks
VARIANTS = {
    "mix": (HeadConfig("gaussian", sigma_ini=0.3, layers=(8,)), HeadConfig("categorical", n_bins=2, layers=(8,))),
    "single": (HeadConfig("gaussian", layers=(8,)),),
}
SEEDS, STEPS = (0, 1, 2), (0, 1000, 2000)
_rng = np.random.default_rng(0)
RETURNS = {(t, v): _rng.uniform(0, 1000, (len(SEEDS), len(STEPS))) for t in TASKS for v in VARIANTS}  # [seed, eval]
WALL = {(t, v): _rng.uniform(0.1, 1, len(SEEDS)) for t in TASKS for v in VARIANTS}  # [seed] seconds per env step
USAGE = {(t, v): _rng.dirichlet(np.ones(len(VARIANTS[v])), (len(SEEDS), len(STEPS))) for t in TASKS for v in VARIANTS}
SUCCESS = {(TASKS[1], v): _rng.integers(0, 6, (len(SEEDS), len(STEPS))) / 5 for v in VARIANTS}  # a success rate, as
# Meta-World logs


def _agent(variant: str) -> AgentConfig:
    return AgentConfig(
        components=VARIANTS[variant], selector=SelectorConfig(layers=(8,)), critic=CriticConfig(layers=(8,))
    )


def _write_run(run, task: str, variant: str, seed: int, params: tuple) -> None:
    """A finished run folder: config, metrics rows as train.py writes them, ``params``."""
    run.mkdir(parents=True)
    config = RunConfig(env=task, preset="custom", seed=seed, steps=STEPS[-1], eval_every=1000, agent=_agent(variant))
    run_dir.write_config(run, config, EnvSpec(task, **SPEC))
    writer = run_dir.MetricsWriter(run / run_dir.METRICS)
    usage = USAGE[task, variant][seed]
    for k, steps in enumerate(STEPS):
        row = {
            "env_steps": steps,
            "eval_return": RETURNS[task, variant][seed, k],
            "eval_return_std": 1.0,
            "eval_return_sample": 0.5 * RETURNS[task, variant][seed, k] + 3.0,
            "wall_time_s": WALL[task, variant][seed] * steps,
        }
        row |= {f"eval_usage_{i}": u for i, u in enumerate(usage[k])}
        if (task, variant) in SUCCESS:
            row["eval_success"] = SUCCESS[task, variant][seed, k]
        if k > 0:  # the learner's metrics start after the first evaluation
            row |= {f"train_usage_{i}": u / 2 + 0.25 for i, u in enumerate(usage[k])}
            row |= {f"train_resp_{i}": u / 4 + 0.375 for i, u in enumerate(usage[k])}
        writer.write(row)
    run_dir.save_params(run, *params)


def _params(variant: str, seed: int) -> tuple:
    """Initial policy and critic parameters; the policy's perturbed, so that the selector depends
    on the state."""
    _, policy_net, critic_net = build_networks(_agent(variant), SPEC["action_dim"])
    key_policy, key_critic, key_noise = jax.random.split(jax.random.PRNGKey(seed), 3)
    policy = policy_net.init(key_policy, jnp.zeros((1, SPEC["obs_dim"])))
    leaves, tree = jax.tree.flatten(policy)
    keys = jax.random.split(key_noise, len(leaves))
    policy = jax.tree.unflatten(tree, [x + 0.5 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys)])
    critic = critic_net.init(key_critic, jnp.zeros((1, SPEC["obs_dim"])), jnp.zeros((1, SPEC["action_dim"])))
    return policy, critic


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep")
    params = {(variant, seed): _params(variant, seed) for variant in VARIANTS for seed in SEEDS}  # shared by the tasks
    for task in TASKS:
        for variant in VARIANTS:
            for seed in SEEDS:
                _write_run(
                    root / task.replace(":", "-") / variant / f"seed_{seed}", task, variant, seed, params[variant, seed]
                )
    return root


def test_find_runs_reads_task_variant_seed(sweep, tmp_path):
    runs = find_runs(sweep)
    assert [(r.task, r.variant, r.seed) for r in runs] == sorted(
        (t, v, s) for t in TASKS for v in VARIANTS for s in SEEDS
    )
    assert runs[0].labels == ["0 gaussian", "1 categorical"]
    one_variant = find_runs(sweep / "dmc-cartpole-swingup" / "single")  # a folder of seed_* folders
    assert {(r.task, r.variant) for r in one_variant} == {("dmc:cartpole-swingup", "single")}
    one_run = find_runs(sweep / "dmc-cartpole-swingup" / "single" / "seed_1")
    assert [(r.variant, r.seed) for r in one_run] == [("single", 1)]
    shutil.copytree(sweep / "dmc-cartpole-swingup" / "single" / "seed_1", tmp_path / "my-run")
    assert [(r.variant, r.seed) for r in find_runs(tmp_path / "my-run")] == [("custom", 1)]  # not seed_*: the preset


def test_bad_folders_are_value_errors(tmp_path, sweep):
    with pytest.raises(ValueError, match="holds no run folders"):
        find_runs(tmp_path)
    with pytest.raises(ValueError, match="no folder"):
        find_runs(tmp_path / "missing")
    with pytest.raises(ValueError, match="holds no run folders"):
        write_report(tmp_path)
    run = tmp_path / "x" / "seed_0"
    run.mkdir(parents=True)
    run_dir.write_config(run, RunConfig(env=TASKS[0], agent=_agent("single")), EnvSpec(TASKS[0], **SPEC))
    with pytest.raises(ValueError, match="has no metrics.csv"):
        read_metrics(find_runs(tmp_path))
    (run / run_dir.METRICS).write_text("")
    with pytest.raises(ValueError, match="metrics.csv is not a readable CSV"):
        read_metrics(find_runs(tmp_path))
    twin = tmp_path / "x" / "seed_9"  # another folder, but the same seed in its config
    twin.mkdir()
    run_dir.write_config(twin, RunConfig(env=TASKS[0], agent=_agent("single")), EnvSpec(TASKS[0], **SPEC))
    with pytest.raises(ValueError, match="are both seed 0"):
        find_runs(tmp_path)
    with pytest.raises(ValueError, match="no variant 'nope'"):
        write_report(sweep, tmp_path / "report", episode_variant="nope", reps=10)


def test_unfinished_runs_get_no_episode_figure(sweep, tmp_path):
    unfinished = tmp_path / "mix"
    shutil.copytree(sweep / "dmc-cartpole-balance" / "mix", unfinished)
    for params in unfinished.glob("seed_*/params.msgpack"):
        params.unlink()
    with pytest.raises(ValueError, match="no run of mix on dmc:cartpole-balance has saved parameters"):
        write_report(unfinished, episode_variant="mix", reps=10)
    assert not (unfinished / "report").exists()  # refused before anything is written
    markdown = write_report(unfinished, reps=10).read_text()
    assert "mix: no finished run (no saved parameters), no episode figure." in markdown
    assert not list((unfinished / "report").glob("episode_*"))


def test_one_run_report_names_the_run_and_its_folder_inside_the_working_directory(sweep, tmp_path, monkeypatch):
    run = tmp_path / "runs" / "main-job"
    shutil.copytree(sweep / "dmc-cartpole-swingup" / "mix" / "seed_1", run)
    monkeypatch.chdir(tmp_path)
    markdown = write_report(run.absolute(), tmp_path / "out", tsne=False, max_steps=5, reps=10).read_text()
    assert markdown.startswith("# Results: runs/main-job\n")  # not the machine's absolute path
    assert "Episode of main-job (5 agent steps" in markdown  # the run itself, not "."
    assert json.loads((tmp_path / "out" / "results.json").read_text())["folder"] == "runs/main-job"
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)  # outside the working directory: the folder as given
    markdown = write_report(run, tmp_path / "out2", tsne=False, max_steps=5, reps=10).read_text()
    assert markdown.startswith(f"# Results: {run}\n")


def test_curves_are_numpy_mean_and_std_over_seeds(sweep, tmp_path):
    metrics = read_metrics(find_runs(sweep))
    stats = curve_stats(metrics)
    for (task, variant), returns in RETURNS.items():
        rows = stats[(stats["task"] == task) & (stats["variant"] == variant)]
        assert rows["env_steps"].tolist() == list(STEPS)
        np.testing.assert_allclose(rows["mean"], returns.mean(axis=0))
        np.testing.assert_allclose(rows["std"], returns.std(axis=0))
        assert (rows["seeds"] == len(SEEDS)).all()
    paths = plot_curves(metrics, tmp_path)
    assert sorted(paths) == sorted(TASKS) and all(p.stat().st_size > 0 for p in paths.values())


def test_usage_is_the_mean_over_seeds(sweep):
    metrics = read_metrics(find_runs(sweep))
    task = TASKS[1]
    evaluation = mean_usage(metrics, task, "mix", "eval_usage", 2)
    np.testing.assert_allclose(evaluation.to_numpy(), USAGE[task, "mix"].mean(axis=0))
    training = mean_usage(metrics, task, "mix", "train_usage", 2)  # no learner metrics at step 0
    assert training.index.tolist() == list(STEPS[1:])
    np.testing.assert_allclose(training.to_numpy(), USAGE[task, "mix"][:, 1:].mean(axis=0) / 2 + 0.25)
    responsibility = mean_usage(metrics, task, "mix", "train_resp", 2)
    np.testing.assert_allclose(responsibility.to_numpy(), USAGE[task, "mix"][:, 1:].mean(axis=0) / 4 + 0.375)


def test_final_returns_and_normalisation(sweep):
    runs = find_runs(sweep)
    metrics = read_metrics(runs)
    final = final_returns(metrics).set_index(["task", "variant", "seed"])
    last2 = final_returns(metrics, last_k=2).set_index(["task", "variant", "seed"])
    for (task, variant), returns in RETURNS.items():
        np.testing.assert_allclose(final.loc[(task, variant), "final_return"], returns[:, -1])
        np.testing.assert_allclose(last2.loc[(task, variant), "final_return"], returns[:, -2:].mean(axis=1))
        assert (final.loc[(task, variant), "env_steps"] == STEPS[-1]).all()
    assert known_maxima(runs) == {task: 1000.0 for task in TASKS}  # dmc: episode length x reward <= 1
    scores, basis = normalize(final.reset_index(), known_maxima(runs))
    np.testing.assert_allclose(scores["score"], scores["final_return"] / 1000)
    # Without a known maximum the best variant's mean final return scores 1.
    frame = pd.DataFrame(
        {
            "task": "gym:Hopper-v5",
            "variant": ["a", "a", "b", "b"],
            "seed": [0, 1, 0, 1],
            "final_return": [100.0, 300.0, 50.0, 70.0],
        }
    )
    scores, basis = normalize(frame, {"gym:Hopper-v5": None})
    np.testing.assert_allclose(scores["score"], [0.5, 1.5, 0.25, 0.35])
    assert basis["gym:Hopper-v5"] == "best variant a (200.0)"
    # All returns <= 0 and no known maximum: no score (the task stays out of the aggregates) ...
    scores, basis = normalize(frame.assign(final_return=-frame["final_return"]), {"gym:Hopper-v5": None})
    assert scores["score"].isna().all() and basis["gym:Hopper-v5"].startswith("none (no known maximum")
    # ... unless a normalisation is given: (return - low) / (high - low).
    scores, basis = normalize(
        frame.assign(final_return=-frame["final_return"]), {"gym:Hopper-v5": None}, {"gym:Hopper-v5": (-400.0, 0.0)}
    )
    np.testing.assert_allclose(scores["score"], (400 - frame["final_return"]) / 400)
    assert basis["gym:Hopper-v5"] == "given: -400 to 0"


def _negative_run(run, seed: int) -> None:
    """A finished one-Gaussian run on Pendulum, whose returns are all negative (no parameters:
    a single component draws no episode figure)."""
    run.mkdir(parents=True)
    config = RunConfig(env="gym:Pendulum-v1", preset="mpo", seed=seed, steps=2000, eval_every=1000)
    run_dir.write_config(run, config, EnvSpec("gym:Pendulum-v1", obs_dim=3, action_dim=1, episode_steps=200))
    writer = run_dir.MetricsWriter(run / run_dir.METRICS)
    for steps in STEPS:
        writer.write(
            {
                "env_steps": steps,
                "eval_return": -1500.0 + steps / 10 + seed,
                "eval_return_std": 5.0,
                "eval_return_sample": -1400.0,
                "wall_time_s": steps / 100,
                "eval_usage_0": 1.0,
            }
        )


def test_report_on_negative_returns_draws_curves_and_tables_and_aggregates_only_given_normalisations(tmp_path, capsys):
    folder = tmp_path / "pendulum"
    for seed in (0, 1):
        _negative_run(folder / f"seed_{seed}", seed)
    args = argparse.ArgumentParser()
    add_arguments(args)
    assert main(args.parse_args([str(folder), "--no-tsne"])) == 0
    results = json.loads((folder / "report" / "results.json").read_text())
    task = results["tasks"]["gym:Pendulum-v1"]
    assert task["variants"]["pendulum"]["final_mean"] == pytest.approx(-1299.5)  # the last rows: -1300, -1299
    assert task["variants"]["pendulum"]["score_mean"] is None and task["normalization"].startswith("none")
    assert (
        results["aggregate"] == {} and (folder / "report" / results["figures"]["curves"]["gym:Pendulum-v1"]).is_file()
    )
    assert "give one with `--normalise TASK=LOW,HIGH`" in (folder / "report" / "results.md").read_text()
    assert main(args.parse_args([str(folder), "--no-tsne", "--normalise", "gym:Pendulum-v1=-1500,0"])) == 0
    results = json.loads((folder / "report" / "results.json").read_text())
    assert results["tasks"]["gym:Pendulum-v1"]["variants"]["pendulum"]["score_mean"] == pytest.approx(200.5 / 1500)
    assert results["aggregate"]["pendulum"]["runs"] == 2
    for bad, message in (
        ("gym:Pendulum-v2=0,1", "no task 'gym:Pendulum-v2' here"),
        ("gym:Pendulum-v1=0", "expected TASK=LOW,HIGH"),
        ("gym:Pendulum-v1=1,0", "LOW must be below"),
    ):
        with pytest.raises(ValueError, match=message):
            main(args.parse_args([str(folder), "--no-tsne", "--normalise", bad]))


def test_aggregate_iqm_median_mean_against_numpy():
    rng = np.random.default_rng(1)
    tasks = {"t0": rng.uniform(size=5), "t1": rng.uniform(size=3), "t2": rng.uniform(size=4)}  # unequal seeds
    rows = [{"task": t, "variant": "v", "seed": s, "score": x} for t, xs in tasks.items() for s, x in enumerate(xs)]
    rows += [{"task": t, "variant": "flat", "seed": s, "score": 0.5} for t in tasks for s in range(2)]
    table = aggregate(pd.DataFrame(rows), reps=500)
    pooled = np.concatenate(list(tasks.values()))
    v = table.loc["v"]
    assert v["iqm"] == pytest.approx(trim_mean(pooled, 0.25))
    assert v["median"] == pytest.approx(np.median([x.mean() for x in tasks.values()]))
    assert v["mean"] == pytest.approx(np.mean([x.mean() for x in tasks.values()]))
    assert (v["tasks"], v["runs"]) == (3, 12)
    for name in ("iqm", "median", "mean"):
        assert v[f"{name}_low"] < v[name] < v[f"{name}_high"]
        assert table.loc["flat", [f"{name}_low", name, f"{name}_high"]].tolist() == pytest.approx([0.5] * 3)
    # IQM by hand: of 8 scores the middle 4 (the lowest and highest 2 cut) are 2, 3, 4, 5.
    by_hand = pd.DataFrame(
        {
            "task": ["a"] * 4 + ["b"] * 4,
            "variant": "h",
            "seed": [0, 1, 2, 3] * 2,
            "score": [7.0, 0.0, 5.0, 2.0, 1.0, 6.0, 3.0, 4.0],
        }
    )
    assert aggregate(by_hand, reps=50).loc["h", "iqm"] == pytest.approx(3.5)


def test_a_variants_intervals_ignore_other_variants_and_row_order():
    """A report's intervals for one variant must not move when another variant's runs join it or
    when runs are listed in another order (same seed, same scores, same interval)."""
    rng = np.random.default_rng()
    rows = pd.DataFrame(
        [
            {"task": f"t{t}", "variant": v, "seed": s, "score": rng.uniform()}
            for v in ("m", "z")
            for t in range(3)
            for s in range(3)
        ]
    )
    alone = aggregate(rows[rows["variant"] == "m"], reps=300).loc["m"]
    joined = pd.concat(
        [rows, pd.DataFrame([{"task": "t0", "variant": "a", "seed": s, "score": rng.uniform()} for s in range(3)])]
    )
    shuffled = joined.sample(frac=1.0, random_state=int(rng.integers(1 << 30)))
    assert aggregate(shuffled, reps=300).loc["m"].to_dict() == pytest.approx(alone.to_dict())
    assert improvement(shuffled, "m", "z", reps=300) == pytest.approx(improvement(rows, "m", "z", reps=300))
    # The interval of the mean of task means against a stratified bootstrap by hand (numpy).
    m = rows[rows["variant"] == "m"]
    tasks = [m.loc[m["task"] == t, "score"].to_numpy() for t in ("t0", "t1", "t2")]
    draws = np.mean([t[rng.integers(len(t), size=(4000, len(t)))].mean(axis=1) for t in tasks], axis=0)
    by_hand = np.percentile(draws, [2.5, 97.5])
    table = aggregate(m, reps=4000).loc["m"]
    assert [table["mean_low"], table["mean_high"]] == pytest.approx(by_hand, abs=0.03)


def test_episode_arrays_are_the_mixture_on_the_visited_states(sweep):
    run = sweep / "dmc-cartpole-swingup" / "mix" / "seed_0"
    T = 20
    first, second = record_episodes(run, episodes=2, max_steps=T)
    M, D, O = 2, SPEC["action_dim"], SPEC["obs_dim"]
    assert first.labels == ("0 gaussian", "1 categorical")
    assert (first.obs.shape, first.probs.shape, first.component_means.shape) == ((T, O), (T, M), (T, M, D))
    assert (first.action.shape, first.acted.shape, first.reward.shape) == ((T, D), (T,), (T,))
    np.testing.assert_allclose(first.probs.sum(axis=1), 1.0, atol=1e-6)
    assert first.probs.std(axis=0).max() > 1e-3  # the perturbed selector depends on the state
    assert not np.array_equal(first.obs, second.obs)  # the second episode starts from another reset
    # The selector probabilities are the saved policy's on the recorded states (batched here) ...
    config = run_dir.read_config(run).config
    mixture, policy_net, critic_net = build_networks(config.agent, D)
    saved = run_dir.load_params(run)
    dist = policy_net.apply(saved["policy"], first.obs)
    np.testing.assert_allclose(first.probs, np.exp(dist["selector"]), atol=1e-5)
    # The executed action is the run's eval_action rule, by default the mode of the component whose
    # mode the saved critic values highest, and that component is the one recorded as acting.
    assert config.eval_action == "critic"
    modes = np.stack([np.asarray(h.mode(p)) for h, p in zip(mixture.heads, dist["components"])], 1)  # [T, M, D]
    q = np.stack([np.asarray(critic_net.apply(saved["critic"], first.obs, modes[:, i])) for i in range(M)], 1)
    np.testing.assert_array_equal(first.acted, q.argmax(axis=1))
    np.testing.assert_allclose(first.action, modes[np.arange(T), first.acted], atol=1e-6)
    means = np.stack([np.asarray(h.mean(p)) for h, p in zip(mixture.heads, dist["components"])], 1)
    np.testing.assert_allclose(first.component_means, means, atol=1e-6)
    # ... and replaying the recorded actions from the same seed revisits those states and rewards.
    env = make_env(config.env, EVAL_SEED, config.action_repeat)
    np.testing.assert_array_equal(env.reset(), first.obs[0])
    for t in range(T):
        step = env.step(first.action[t])
        assert step.reward == pytest.approx(first.reward[t])
        if t + 1 < T:
            np.testing.assert_allclose(step.obs, first.obs[t + 1], atol=1e-6)
    env.close()


def test_write_report_files_and_numbers(sweep):
    path = write_report(sweep, max_steps=15, tsne_episodes=2, reps=200)
    out = sweep / "report"
    assert path == out / "results.md"
    slugs = [t.replace(":", "-") for t in TASKS]
    expected = [f"curves_{s}.png" for s in slugs] + [
        f"{kind}_{s}_mix.png" for s in slugs for kind in ("usage", "episode", "tsne")
    ]
    assert sorted(p.name for p in out.iterdir()) == sorted(expected + ["results.md", "results.json"])
    assert all(p.stat().st_size > 0 for p in out.iterdir())
    results = json.loads((out / "results.json").read_text())
    markdown = path.read_text()
    for (task, variant), returns in RETURNS.items():
        entry = results["tasks"][task]["variants"][variant]
        final, curve = returns[:, -1], returns.mean(axis=0)
        assert entry["final_mean"] == pytest.approx(final.mean())
        assert entry["final_std"] == pytest.approx(final.std())
        assert (entry["best_mean"], entry["best_steps"]) == (pytest.approx(curve.max()), STEPS[curve.argmax()])
        assert entry["seeds"] == list(SEEDS) and entry["final_returns"] == pytest.approx(final.tolist())
        sampled = 0.5 * final + 3.0
        assert (entry["sample_final_mean"], entry["sample_final_std"]) == (
            pytest.approx(sampled.mean()),
            pytest.approx(sampled.std()),
        )
        success = SUCCESS[task, variant][:, -1] if (task, variant) in SUCCESS else None
        if success is None:
            assert "success_final_mean" not in entry
        else:
            assert (entry["success_final_mean"], entry["success_final_std"]) == (
                pytest.approx(success.mean()),
                pytest.approx(success.std()),
            )
        success_cell = "" if success is None else f" | {success.mean():.2f} ± {success.std():.2f}"
        assert (
            f"| {variant} | {final.mean():.1f} ± {final.std():.1f} | {sampled.mean():.1f} ± {sampled.std():.1f} | "
            f"{curve.max():.1f} at {STEPS[curve.argmax()]}{success_cell} | 3 | {STEPS[-1]} | "
            f"{final.mean() / 1000:.3f} |"
        ) in markdown
    assert (
        markdown.count(
            "| variant | final return (mean ± std) | sampled (mean ± std) | best | success (mean ± std) "
            "| seeds | steps | score |\n|---|---|---|---|---|---|---|---|"
        )
        == 1
    )  # TASKS[1] only
    for variant in VARIANTS:
        scores = np.concatenate([RETURNS[t, variant][:, -1] for t in TASKS]) / 1000
        assert results["aggregate"][variant]["iqm"] == pytest.approx(trim_mean(scores, 0.25))
        assert results["aggregate"][variant]["runs"] == len(TASKS) * len(SEEDS)
    episodes = results["figures"]["episodes"]
    assert [(e["task"], e["variant"], e["steps"]) for e in episodes] == [(t, "mix", 15) for t in sorted(TASKS)]
    assert all(f"({e['png']})" in markdown and f"({e['tsne_png']})" in markdown for e in episodes)


def test_cli_reports_one_task_with_the_named_variant(sweep, tmp_path, capsys):
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    out = tmp_path / "one-task"
    args = parser.parse_args(
        [
            str(sweep / "dmc-cartpole-swingup"),
            "--out",
            str(out),
            "--episode-variant",
            "single",
            "--no-tsne",
            "--last-k",
            "2",
        ]
    )
    assert main(args) == 0
    assert capsys.readouterr().out.strip() == str(out / "results.md")
    names = {p.name for p in out.iterdir()}
    assert {"episode_dmc-cartpole-swingup_single.png", "usage_dmc-cartpole-swingup_mix.png"} <= names
    assert not any(
        name.startswith("tsne") or name.endswith("_mix.png") and name.startswith("episode") for name in names
    )
    results = json.loads((out / "results.json").read_text())
    assert list(results["tasks"]) == ["dmc:cartpole-swingup"]
    entry = results["tasks"]["dmc:cartpole-swingup"]["variants"]["mix"]
    assert entry["final_mean"] == pytest.approx(RETURNS["dmc:cartpole-swingup", "mix"][:, -2:].mean())


def test_improvement_is_rliables_probability_of_improvement():
    from rliable.metrics import probability_of_improvement

    rng = np.random.default_rng(2)
    x, y = rng.uniform(size=(4, 3)), rng.uniform(size=(4, 3)) + 0.2  # [runs, tasks]
    y[:, 1] = x[:, 1]  # a task where the two are equal: 1/2
    rows = [
        {"task": f"t{t}", "variant": name, "seed": s, "score": a[s, t]}
        for name, a in (("x", x), ("y", y))
        for s in range(4)
        for t in range(3)
    ]
    p = improvement(pd.DataFrame(rows), "x", "y", reps=300)
    assert p["point"] == pytest.approx(probability_of_improvement(x, y))
    assert p["low"] <= p["point"] <= p["high"] and p["tasks"] == 3
    unequal = pd.DataFrame(
        [{"task": "t", "variant": "x", "seed": s, "score": v} for s, v in enumerate([1.0, 3.0])]
        + [{"task": "t", "variant": "y", "seed": s, "score": v} for s, v in enumerate([0.0, 2.0, 3.0])]
    )
    assert improvement(unequal, "x", "y", reps=50)["point"] == pytest.approx((1 + 0 + 0 + 1 + 1 + 0.5) / 6)
    with pytest.raises(ValueError, match="share no task"):
        improvement(unequal.assign(task=["a", "a", "b", "b", "b"]), "x", "y", reps=10)


STUDY = """
title = "A test study"
runs = "runs"
commit = "abc1234"
[commits]
later = "def5678"
[[figures]]
name = "fig-a"
title = "Figure A"
sweeps = ["sweep-a", "later"]
mixture = "mix"
against = ["single", "nope"]
[[episodes]]
sweep = "sweep-a"
task = "dmc:cartpole-swingup"
variant = "mix"
seed = 1
[[episodes]]
sweep = "later"
task = "dmc:cartpole-swingup"
variant = "mix"
seed = 0
"""


def test_study_tables_comparisons_and_provenance(sweep, tmp_path, capsys):
    from rliable.metrics import probability_of_improvement

    from hmp.cli import main as hmp
    from hmp.sweep import SWEEP_FILE

    runs = tmp_path / "runs"
    shutil.copytree(sweep, runs / "sweep-a", ignore=shutil.ignore_patterns("report"))
    (runs / "sweep-a" / SWEEP_FILE).write_text(
        json.dumps(
            {
                "experiment": "x",
                "tasks": list(TASKS),
                "seeds": list(SEEDS),
                "steps": STEPS[-1],
                "overrides": [],
                "variants": list(VARIANTS),
            }
        )
    )
    unfinished = runs / "sweep-a" / "dmc-cartpole-balance" / "single" / "seed_2"
    (unfinished / run_dir.PARAMS).unlink()  # still training: tabled, left out of the comparisons
    starting = runs / "sweep-a" / "dmc-cartpole-swingup" / "late" / "seed_0"  # no evaluation row yet
    starting.mkdir(parents=True)
    run_dir.write_config(starting, RunConfig(env=TASKS[0], agent=_agent("single")), EnvSpec(TASKS[0], **SPEC))
    (starting / run_dir.METRICS).write_text("env_steps,eval_return\n")
    for config in (runs / "sweep-a").rglob(run_dir.CONFIG):  # the code each run recorded; one from before
        data = json.loads(config.read_text())  # runs recorded it, which the study's commit names
        assert data["code"] == run_dir.code_version()
        data["code"] = {"hmp": "0.1.0", "commit": "1234567", "modified": "balance/mix/seed_0" in str(config)}
        if "balance/single/seed_0" in str(config):
            del data["code"]
        if "swingup/mix/seed_2" in str(config):  # resumed on other code: listed too
            data["resumed"] = [{"env_steps": 10, "hmp": "0.1.0", "commit": "7654321", "modified": False}]
        config.write_text(json.dumps(data))
    (tmp_path / "study.toml").write_text(STUDY)
    path = write_study(tmp_path / "study.toml", tmp_path / "out", reps=300, max_steps=10)
    results, markdown = json.loads((tmp_path / "out" / "study.json").read_text()), path.read_text()
    episode_params = "sweep-a.dmc-cartpole-swingup.mix.seed_1.params.msgpack"
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [
        "episode_dmc-cartpole-swingup_mix.png",
        "fig-a.png",
        "record.json",
        "study.json",
        "study.md",
        episode_params,
        "usage_dmc-cartpole-balance_mix.png",
        "usage_dmc-cartpole-swingup_mix.png",
    ]
    assert "![usage mix](usage_dmc-cartpole-swingup_mix.png)" in path.read_text()
    # The record: every finished run's config, metrics and mark in one file, the episode run's
    # parameters beside it; restored, a sweep that hmp report reads with the same numbers.
    record = json.loads((tmp_path / "out" / "record.json").read_text())
    finished = [
        f"sweep-a/{t.replace(':', '-')}/{v}/seed_{s}"
        for t in sorted(TASKS)
        for v in sorted(VARIANTS)
        for s in SEEDS
        if (t, v, s) != ("dmc:cartpole-balance", "single", 2)
    ]
    assert sorted(record["files"]) == sorted(
        ["sweep-a/sweep.json"]
        + [f"{run}/{name}" for run in finished for name in ("config.json", "metrics.csv", "finished.json")]
    )
    for run in finished:  # each run's folder named inside the runs folder, not by this machine's path
        assert json.loads(record["files"][f"{run}/config.json"])["run"]["out"] == run
    assert record["binary"] == {"sweep-a/dmc-cartpole-swingup/mix/seed_1/params.msgpack": episode_params}
    assert (tmp_path / "out" / episode_params).read_bytes() == (
        runs / "sweep-a" / "dmc-cartpole-swingup" / "mix" / "seed_1" / run_dir.PARAMS
    ).read_bytes()
    assert json.loads(record["files"][f"{finished[0]}/finished.json"]) == {"env_steps": STEPS[-1]}  # made for it
    restored = tmp_path / "restored"
    assert hmp(["restore", str(tmp_path / "out" / "record.json"), str(restored)]) == 0
    assert f"restored {len(finished)} finished runs" in capsys.readouterr().out
    original = read_metrics([r for r in find_runs(runs / "sweep-a") if run_dir.finished(r.path)])
    pd.testing.assert_frame_equal(read_metrics(find_runs(restored / "sweep-a")), original.reset_index(drop=True))
    (figure,) = results["figures"]
    assert [(s["sweep"], s["commit"], s["started"]) for s in figure["sweeps"]] == [
        ("sweep-a", "abc1234", True),
        ("later", "def5678", False),
    ]
    assert figure["sweeps"][0]["trials_finished"] == 3 and figure["sweeps"][0]["trials"] == 4
    assert (
        figure["sweeps"][0]["runs_starting"] == 1 and "late" not in figure["tasks"]["dmc:cartpole-swingup"]["variants"]
    )
    assert "| sweep-a | `1234567`, `1234567+modified`, `7654321`, `abc1234` | 3 of 4 (1 run starting) |" in markdown
    assert "| later | `def5678` | not started | |" in markdown
    assert "hmp sweep x --tasks dmc:cartpole-swingup dmc:cartpole-balance --seeds 0,1,2 --steps 2000" in markdown
    for (task, variant), returns in RETURNS.items():
        entry = figure["tasks"][task]["variants"][variant]
        assert entry["final_mean"] == pytest.approx(returns[:, -1].mean())
        assert entry["seeds_finished"] == (2 if (task, variant) == ("dmc:cartpole-balance", "single") else 3)
    assert list(figure["tasks"]["dmc:cartpole-swingup"]["variants"]) == ["mix", "single"]  # the mixture first
    single, nope = figure["comparisons"]
    assert nope == {"mixture": "mix", "other": "nope", "tasks": []}
    assert "| nope | none with finished runs of both |" in markdown
    mix_scores = np.stack([RETURNS[t, "mix"][:, -1] for t in TASKS], 1) / 1000  # [seeds, tasks]
    single_scores = np.stack([RETURNS[t, "single"][:, -1] for t in TASKS], 1) / 1000
    assert (single["mixture"], single["other"]) == ("mix", "single")
    assert single["mixture_iqm"]["iqm"] == pytest.approx(trim_mean(mix_scores.ravel(), 0.25))
    kept = np.concatenate([single_scores[:, 0], single_scores[:2, 1]])  # TASKS[1]'s seed 2 unfinished
    assert (single["other_iqm"]["iqm"], single["other_iqm"]["runs"]) == (pytest.approx(trim_mean(kept, 0.25)), 5)
    by_task = [
        probability_of_improvement(mix_scores[:, [0]], single_scores[:, [0]]),
        probability_of_improvement(mix_scores[:, [1]], single_scores[:2, [1]]),
    ]
    assert single["improvement"]["point"] == pytest.approx(np.mean(by_task))
    m, o, p = single["mixture_iqm"], single["other_iqm"], single["improvement"]
    assert (
        f"| single | dmc:cartpole-balance, dmc:cartpole-swingup | 6 / 5 | {m['iqm']:.3f} [{m['iqm_low']:.3f}, "
        f"{m['iqm_high']:.3f}] | {o['iqm']:.3f} [{o['iqm_low']:.3f}, {o['iqm_high']:.3f}] | "
        f"{p['point']:.2f} [{p['low']:.2f}, {p['high']:.2f}] |"
    ) in markdown
    episode, missing = results["episodes"]
    assert (episode["run"], episode["steps"]) == ("sweep-a/dmc-cartpole-swingup/mix/seed_1", 10)
    assert missing["run"] is None and "hmp-nc" not in markdown
    assert "mix on dmc:cartpole-swingup, seed 0 (later): not finished yet." in markdown

    # The record alone (--runs) draws the same study: the same finished runs, comparisons and episode.
    write_study(
        tmp_path / "study.toml", tmp_path / "again", runs=tmp_path / "out" / "record.json", reps=300, max_steps=10
    )
    again = json.loads((tmp_path / "again" / "study.json").read_text())
    (figure_again,) = again["figures"]
    assert figure_again["sweeps"][0]["trials_finished"] == 3
    for (task, variant), returns in RETURNS.items():
        entry = figure_again["tasks"][task]["variants"][variant]
        assert entry["seeds_finished"] == len(entry["seeds"])  # the unfinished run is not in the record
        assert entry["final_mean"] == pytest.approx(
            returns[[s for s in SEEDS if (task, variant, s) != ("dmc:cartpole-balance", "single", 2)], -1].mean()
        )
    assert [(c["tasks"], c.get("mixture_iqm", {}).get("iqm")) for c in figure_again["comparisons"]] == [
        (c["tasks"], c.get("mixture_iqm", {}).get("iqm")) for c in figure["comparisons"]
    ]
    assert again["episodes"][0]["return"] == episode["return"]

    # A sweep that has written its sweep.json but no run yet (stopped by --start-before before its
    # first trial) is started, with no trial finished.
    (runs / "later").mkdir()
    shutil.copy(runs / "sweep-a" / SWEEP_FILE, runs / "later" / SWEEP_FILE)
    write_study(tmp_path / "study.toml", tmp_path / "empty", reps=10, max_steps=10)
    later = json.loads((tmp_path / "empty" / "study.json").read_text())["figures"][0]["sweeps"][1]
    assert (later["sweep"], later["started"], later["trials_finished"], later["runs_starting"]) == ("later", True, 0, 0)
    shutil.rmtree(runs / "later")

    # A new record replaces the last one, with the parameters files it named: here the episode
    # run's parameters are gone (it stays finished by its mark), so the study keeps none.
    episode_run = runs / "sweep-a" / "dmc-cartpole-swingup" / "mix" / "seed_1"
    run_dir.mark_finished(episode_run, STEPS[-1])
    (episode_run / run_dir.PARAMS).unlink()
    write_study(tmp_path / "study.toml", tmp_path / "out", reps=10, max_steps=10)
    assert not (tmp_path / "out" / episode_params).exists()
    assert json.loads((tmp_path / "out" / "record.json").read_text())["binary"] == {}

    # Compute: every evaluated run's last env steps; per trial, its slowest seed's wall time.
    (compute,) = results["compute"]  # "later" has not started
    assert (compute["sweep"], compute["runs"], compute["runs_finished"]) == ("sweep-a", 12, 11)
    assert compute["env_steps"] == 12 * STEPS[-1]
    assert compute["trial_hours"] == pytest.approx(sum(WALL[key].max() * STEPS[-1] for key in WALL) / 3600)
    assert f"| all | 12 (11) | {12 * STEPS[-1]:,} | {compute['trial_hours']:.2f} |" in markdown


def test_a_variant_run_again_in_another_sweep_gets_its_own_usage_figure(sweep, tmp_path):
    """Two sweeps that ran the same task and variant, drawn in two figures: neither usage figure
    overwrites the other; a third figure drawing the first sweep again keeps its name."""
    from hmp.sweep import SWEEP_FILE

    spec = {"experiment": "x", "tasks": list(TASKS), "seeds": list(SEEDS), "steps": STEPS[-1], "overrides": []}
    for name, variants in (("sweep-a", ["mix"]), ("sweep-b", ["mix", "single"])):
        shutil.copytree(sweep, tmp_path / "runs" / name, ignore=shutil.ignore_patterns("report", "late"))
        (tmp_path / "runs" / name / SWEEP_FILE).write_text(json.dumps(spec | {"variants": variants}))
    figure = '[[figures]]\nname = "{}"\ntitle = "T"\nsweeps = ["{}"]\nmixture = "mix"\nagainst = []\n'
    (tmp_path / "study.toml").write_text(
        'title = "t"\nruns = "runs"\ncommit = "abc1234"\n'
        + "".join(figure.format(*pair) for pair in (("fig-a", "sweep-a"), ("fig-b", "sweep-b"), ("fig-c", "sweep-a")))
    )
    write_study(tmp_path / "study.toml", tmp_path / "out", reps=50)
    figures = json.loads((tmp_path / "out" / "study.json").read_text())["figures"]
    usage = {f["name"]: {u["png"] for u in f["usage"] if u["task"] == "dmc:cartpole-swingup"} for f in figures}
    assert usage == {
        "fig-a": {"usage_dmc-cartpole-swingup_mix.png"},
        "fig-b": {"usage_dmc-cartpole-swingup_mix_fig-b.png"},
        "fig-c": {"usage_dmc-cartpole-swingup_mix.png"},
    }
    for name in ("usage_dmc-cartpole-swingup_mix.png", "usage_dmc-cartpole-swingup_mix_fig-b.png"):
        assert (tmp_path / "out" / name).stat().st_size > 0


def test_bad_study_files_are_one_line_errors(tmp_path, capsys):
    from hmp.cli import main as hmp

    cases = {
        "title = 1\n": "title must be a string",
        'title = "t"\nruns = "r"\ncommit = "c"\n': "no [[figures]]",
        'title = "t"\nruns = "r"\ncommit = "c"\ncolour = 1\n': "unknown key 'colour'",
        'title = "t"\nruns = "r"\ncommit = "c"\n[[figures]]\nname = "a"\n': "each [[figures]] needs exactly",
        "title = [": "is not a readable study file",
        'title = "t"\nruns = "nowhere"\ncommit = "c"\n[[figures]]\nname = "a"\ntitle = "A"\nsweeps = ["s"]\n'
        'mixture = "m"\nagainst = []\n': "its runs folder",
    }
    for k, (text, message) in enumerate(cases.items()):
        (tmp_path / f"s{k}.toml").write_text(text)
        assert hmp(["report", str(tmp_path / f"s{k}.toml")]) == 2
        error = capsys.readouterr().err
        assert message in error and error.count("\n") == 1
    last = tmp_path / f"s{len(cases) - 1}.toml"  # --runs: another runs folder, which must exist; a study's only
    assert hmp(["report", str(last), "--runs", str(tmp_path / "gone")]) == 2
    assert "its runs folder" in capsys.readouterr().err
    assert hmp(["report", str(tmp_path), "--runs", str(tmp_path)]) == 2
    assert "--runs applies to a study file" in capsys.readouterr().err
    assert not any(p.is_dir() for p in tmp_path.iterdir())  # nothing written


# How each queue script writes a sweep line: (sweep folder, experiment, variants).
_SWEEP_LINES = {
    "paper-figures.sh": r"sweep (\S+)\s+(\S+)\s+.*? -- (.+)$",
    "credit.sh": r"^\s*(?:\{ )?(?:SEEDS=\S+ )?sweep (\S+) (\S+) \S+ ([^;]+?)(?:; \} &)?$",
}


def _queued_sweeps(script: str) -> dict:
    """docs/results/scripts/SCRIPT's sweep lines -> {sweep folder: (experiment, [variants])}."""
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "results" / "scripts" / script).read_text()
    queued = {}
    for line in text.splitlines():
        if match := re.match(_SWEEP_LINES[script], line):
            queued[match.group(1)] = (match.group(2), match.group(3).split())
    assert queued, f"no sweep lines found in {script}"
    return queued


def _assert_figures_find_their_variants(study: dict, available: dict) -> None:
    """Every figure's sweeps are in ``available`` (sweep -> variant names), and its mixture and
    the variants it is compared with are among theirs."""
    for figure in study["figures"]:
        variants = set()
        for sweep in figure["sweeps"]:
            assert sweep in available, f"{figure['name']}: sweep {sweep} is neither queued nor recorded"
            variants |= set(available[sweep])
        assert {figure["mixture"], *figure["against"]} <= variants, figure["name"]


def test_the_paper_study_names_sweeps_and_variants_its_queue_runs():
    """docs/results/paper-figures.toml against docs/results/scripts/paper-figures.sh and hmp's experiments:
    a typo in a sweep or variant name would otherwise show as 'not started' for ever."""
    from pathlib import Path

    import tomllib

    from hmp.experiments import get

    results = Path(__file__).resolve().parents[1] / "docs" / "results"
    study = tomllib.loads((results / "paper-figures.toml").read_text())
    queued = _queued_sweeps("paper-figures.sh")
    for experiment, names in queued.values():
        assert all(name in get(experiment).variants for name in names), (experiment, names)
    _assert_figures_find_their_variants(study, {sweep: names for sweep, (_, names) in queued.items()})
    for episode in study["episodes"]:
        assert episode["variant"] in queued[episode["sweep"]][1]


def test_the_credit_study_names_sweeps_and_variants_that_exist():
    """docs/results/credit.toml: every figure's sweeps and variants are queued in credit.sh or
    paper-figures.sh (as experiments' variants) or recorded in credit/record.json (a copied row)."""
    from pathlib import Path

    import tomllib

    from hmp.analysis.record import read_record
    from hmp.experiments import get

    results = Path(__file__).resolve().parents[1] / "docs" / "results"
    study = tomllib.loads((results / "credit.toml").read_text())
    available = {}  # sweep folder -> variant names it holds or will hold
    for script in _SWEEP_LINES:
        for sweep, (experiment, names) in _queued_sweeps(script).items():
            assert all(name in get(experiment).variants for name in names), (script, sweep, names)
            available.setdefault(sweep, set()).update(names)
    for path in read_record(results / "credit" / "record.json")["files"]:
        parts = Path(path).parts
        if len(parts) >= 4:  # SWEEP/TASK/VARIANT/seed_S/file
            available.setdefault(parts[0], set()).add(parts[2])
    _assert_figures_find_their_variants(study, available)
    assert set(study["commits"]) <= set(available)


def test_a_record_restores_what_is_missing_and_keeps_what_is_there(tmp_path, capsys):
    from hmp.analysis.record import read_record, restore, write_record
    from hmp.cli import main as hmp

    rng = np.random.default_rng()
    source = tmp_path / "runs"
    files = {source / "s" / "sweep.json": '{"steps": 10}'}
    for seed in (0, 1):
        for name in (run_dir.CONFIG, run_dir.METRICS, run_dir.FINISHED):
            files[source / "s" / "t" / "v" / f"seed_{seed}" / name] = f"{name} of seed {seed} {rng.integers(1 << 30)}"
    params = {source / "s" / "t" / "v" / "seed_1" / run_dir.PARAMS: rng.bytes(1000)}
    write_record(source, files, params, tmp_path / "record.json")
    assert (tmp_path / "s.t.v.seed_1.params.msgpack").read_bytes() == next(iter(params.values()))

    target = tmp_path / "target"
    ahead = target / "s" / "t" / "v" / "seed_0"  # this machine's own seed 0, further on: kept whole
    ahead.mkdir(parents=True)
    (ahead / run_dir.CONFIG).write_text("mine")
    (target / "s" / "sweep.json").write_text("mine too")
    assert restore(tmp_path / "record.json", target) == (1, 1)
    written = {p.relative_to(target).as_posix(): p.read_bytes() for p in target.rglob("*") if p.is_file()}
    expected = {
        path.relative_to(source).as_posix(): text.encode() for path, text in files.items() if "seed_1" in str(path)
    } | {
        "s/t/v/seed_1/params.msgpack": next(iter(params.values())),
        "s/t/v/seed_0/config.json": b"mine",
        "s/sweep.json": b"mine too",
    }
    assert written == expected
    assert restore(tmp_path / "record.json", target) == (0, 2) and written == {
        p.relative_to(target).as_posix(): p.read_bytes() for p in target.rglob("*") if p.is_file()
    }

    data = json.loads((tmp_path / "record.json").read_text())
    bad = {
        "not json": "{",
        "not a record": json.dumps({"files": {}}),
        "outside": json.dumps(data | {"files": {"../x": "y"}}),
        "missing beside": json.dumps(data | {"binary": {"s/p": "gone.msgpack"}}),
    }
    messages = [
        "is not a readable record",
        "is not a study record",
        "'../x' is not a path inside a runs folder",
        "gone.msgpack, which it names, is not beside it",
    ]
    for (name, text), message in zip(bad.items(), messages):
        (tmp_path / f"{name}.json").write_text(text)
        with pytest.raises(ValueError, match=message):
            read_record(tmp_path / f"{name}.json")
        assert hmp(["restore", str(tmp_path / f"{name}.json"), str(tmp_path / "never")]) == 2
        assert message.split("'")[0] in capsys.readouterr().err
    assert not (tmp_path / "never").exists()
