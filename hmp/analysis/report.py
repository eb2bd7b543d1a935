"""The report of a sweep, of one variant's seeds or of one run: figures, results.md, results.json.

``write_report(folder)`` writes into ``folder/report/``:

    curves_<task>.png             learning curves, mean +- std over seeds, one line per variant
    usage_<task>_<variant>.png    selector usage over training (variants with > 1 component)
    episode_<task>_<variant>.png  one deterministic episode (paper Figure 2)
    tsne_<task>_<variant>.png     t-SNE of the states of a few such episodes
    results.md                    per task a table of the variants' final returns, then the
                                  aggregate over tasks (IQM, median, mean with 95% CIs)
    results.json                  the same numbers

Episodes are drawn for every variant with more than one component, or for the one named; each
uses the variant's lowest seed that saved its parameters (params.msgpack appears when a run
finishes). A mixture variant none of whose runs has finished is listed as such.

Everything is written into a temporary folder first and moved into place at the end, so a
report that fails writes nothing. A run whose lock is held (it is being trained) and a
metrics.csv whose last row was cut off mid-write (that row is left out) are reported on stderr
and in results.json.
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

REPORT, MARKDOWN, JSON = "report", "results.md", "results.json"


def write_report(
    folder,
    out_folder=None,
    episode_variant: str | None = None,
    tsne: bool = True,
    *,
    last_k: int = 1,
    tsne_episodes: int = 3,
    max_steps: int | None = None,
    reps: int = 10_000,
    normalise: list[str] = (),
) -> Path:
    """Write the report (module docstring) and return the path of results.md.

    ``last_k``: final return = mean of the last k evaluations (scores.py); ``max_steps`` cuts
    the episodes after that many agent steps; ``reps``: bootstrap replications; ``normalise``:
    "TASK=LOW,HIGH" items (scores.parse_normalise) for tasks without a known maximum.
    """
    # Imported here, not at the top: they load JAX, pandas, matplotlib, scikit-learn and rliable,
    # and the command line builds its parser from add_arguments for every command.
    from hmp.analysis.aggregate import aggregate
    from hmp.analysis.curves import plot_curves
    from hmp.analysis.runs import by_variant, find_runs, read_metrics
    from hmp.analysis.scores import final_returns, known_maxima, normalize, parse_normalise
    from hmp.analysis.usage import plot_usage
    from hmp.run_dir import lock_holder

    runs = find_runs(folder)
    given = parse_normalise(normalise, {run.task for run in runs})
    episode_runs = _episode_runs(by_variant(runs), episode_variant)  # bad names fail before anything is written
    in_training = {str(run.path): holder for run in runs if (holder := lock_holder(run.path)) is not None}
    for path, holder in in_training.items():
        print(f"hmp: warning: {path} is being trained by {holder}; reporting its rows so far", file=sys.stderr)
    metrics = read_metrics(runs)
    for path in metrics.attrs["incomplete"]:
        print(f"hmp: warning: the last row of {path} is incomplete (cut off mid-write); left out", file=sys.stderr)
    scores, basis = normalize(final_returns(metrics, last_k), known_maxima(runs), given)
    scored = scores.dropna(subset=["score"])  # the aggregates: tasks with a normalisation only
    final = Path(out_folder) if out_folder is not None else Path(folder) / REPORT
    with tempfile.TemporaryDirectory(prefix="hmp-report-") as staging:  # removed, whatever happens
        out = Path(staging)
        results = {
            "folder": _shown_folder(folder),
            "last_k": last_k,
            "bootstrap_reps": reps,
            "tasks": {
                task: {"normalization": basis[task], "variants": summary}
                for task, summary in task_summaries(metrics, scores, last_k).items()
            },
            "aggregate": aggregate(scored, reps).to_dict(orient="index") if not scored.empty else {},
            "figures": {
                "curves": {task: p.name for task, p in plot_curves(metrics, out).items()},
                "usage": [
                    {"task": task, "variant": variant, "png": p.name}
                    for (task, variant), p in plot_usage(metrics, runs, out).items()
                ],
                "episodes": episode_figures(episode_runs, Path(folder), out, tsne, tsne_episodes, max_steps),
            },
            "in_training": in_training,
            "incomplete_last_rows": metrics.attrs["incomplete"],
        }
        (out / JSON).write_text(json.dumps(results, indent=2))
        (out / MARKDOWN).write_text(_markdown(results))
        final.mkdir(parents=True, exist_ok=True)
        for file in out.iterdir():
            shutil.move(file, final / file.name)
    return final / MARKDOWN


def task_summaries(metrics, scores, last_k: int = 1) -> dict[str, dict[str, dict]]:
    """task -> variant -> final return mean and std over seeds, the best point of the
    mean-over-seeds curve, the seeds, their final returns, scores and env steps; and where the runs
    logged them, the final stochastic return (eval_return_sample) and success rate (eval_success,
    Meta-World) mean and std over seeds, as sample_final_* and success_final_*."""
    from hmp.analysis.curves import curve_stats
    from hmp.analysis.scores import final_returns

    curves = curve_stats(metrics).groupby(["task", "variant"])
    logged = {
        name: final_returns(metrics.dropna(subset=[column]), last_k, column).groupby(["task", "variant"])
        for name, column in (("sample", "eval_return_sample"), ("success", "eval_success"))
        if column in metrics
    }
    summaries: dict[str, dict[str, dict]] = {}
    for (task, variant), rows in scores.groupby(["task", "variant"]):
        curve = curves.get_group((task, variant))
        best = curve.loc[curve["mean"].idxmax()]
        summaries.setdefault(task, {})[variant] = {
            "final_mean": float(rows["final_return"].mean()),
            "final_std": float(rows["final_return"].std(ddof=0)),
            "best_mean": float(best["mean"]),
            "best_steps": int(best["env_steps"]),
            "score_mean": _number(rows["score"].mean()),
            "seeds": [int(s) for s in rows["seed"]],
            "final_returns": [float(r) for r in rows["final_return"]],
            "env_steps": [int(s) for s in rows["env_steps"]],
        }
        for name, groups in logged.items():
            if (task, variant) in groups.groups:
                values = groups.get_group((task, variant))["final_return"]
                summaries[task][variant] |= {
                    f"{name}_final_mean": float(values.mean()),
                    f"{name}_final_std": float(values.std(ddof=0)),
                }
    return summaries


def _number(x) -> float | None:
    """A float for results.json, None for NaN (which JSON has not)."""
    return None if np.isnan(x) else float(x)


def _episode_runs(groups, variant: str | None) -> dict:
    """(task, variant) -> the run to draw episodes of, None where no run has finished; see the
    module docstring. ValueError for an unknown ``variant`` or one without a finished run."""
    from hmp import run_dir

    names = sorted({name for _, name in groups})
    if variant is not None and variant not in names:
        raise ValueError(f"no variant {variant!r} here; variants: {', '.join(names)}")
    chosen = {}
    for (task, name), group in groups.items():
        if name == variant if variant is not None else len(group[0].labels) > 1:
            finished = [run for run in group if (run.path / run_dir.PARAMS).is_file()]
            if not finished and variant is not None:
                raise ValueError(f"no run of {name} on {task} has saved parameters ({run_dir.PARAMS})")
            chosen[task, name] = finished[0] if finished else None
    return chosen


def _shown_folder(folder) -> str:
    """The reported folder as results.md names it: relative to the working directory when it lies
    inside it (so a report committed to a repository names no folder of the machine it was made
    on), otherwise as given."""
    try:
        return Path(folder).absolute().relative_to(Path.cwd()).as_posix()
    except ValueError:
        return str(folder)


def episode_figures(
    episode_runs: dict, folder: Path, out: Path, tsne: bool, tsne_episodes: int, max_steps
) -> list[dict]:
    """Figure 2 (and t-SNE) of each chosen run."""
    from hmp.analysis.embedding import plot_embedding
    from hmp.analysis.episode import plot_episode, record_episodes
    from hmp.run_dir import slug

    figures = []
    for (task, name), run in episode_runs.items():
        entry = {"task": task, "variant": name, "run": None}
        if run is not None:
            # The run's path inside the reported folder; the run's own name when the folder is the run.
            inside = run.path.relative_to(folder)
            entry["run"] = inside.as_posix() if inside.parts else run.path.name
            episodes = record_episodes(run.path, tsne_episodes if tsne else 1, max_steps=max_steps)
            title, stem = f"{name} on {task}, seed {run.seed}", f"{slug(task)}_{slug(name)}"
            entry |= {
                "return": float(episodes[0].reward.sum()),
                "steps": len(episodes[0].reward),
                "png": plot_episode(episodes[0], out / f"episode_{stem}.png", title).name,
            }
            if tsne:
                entry["tsne_png"] = plot_embedding(episodes, out / f"tsne_{stem}.png", title).name
        figures.append(entry)
    return figures


def _steps(steps: list[int]) -> str:
    return str(steps[0]) if min(steps) == max(steps) else f"{min(steps)}–{max(steps)}"


def return_header(variants: dict) -> str:
    """The header cells of return_cells for one task's task_summaries entries: a success column
    where any of them logged eval_success."""
    return "final return (mean ± std) | sampled (mean ± std) | best" + (
        " | success (mean ± std)" if _logs_success(variants) else ""
    )


def _logs_success(variants: dict) -> bool:
    return any("success_final_mean" in v for v in variants.values())


def return_cells(v: dict, variants: dict) -> str:
    """A task_summaries entry's final return, sampled return, best (and success rate, where
    return_header has the column) as markdown table cells."""

    def cell(prefix: str, digits: int) -> str:  # prefix "", "sample_" or "success_"
        mean, std = v.get(f"{prefix}final_mean"), v.get(f"{prefix}final_std")
        return "–" if mean is None else f"{mean:.{digits}f} ± {std:.{digits}f}"

    cells = f"{cell('', 1)} | {cell('sample_', 1)} | {v['best_mean']:.1f} at {v['best_steps']}"
    return cells + (f" | {cell('success_', 2)}" if _logs_success(variants) else "")


def table_head(header: str) -> list[str]:
    """A markdown table's header line and its separator line."""
    return [header, "|---" * (header.count("|") - 1) + "|"]


def _markdown(results: dict) -> str:
    k = results["last_k"]
    final = "final evaluation" if k == 1 else f"mean of the last {k} evaluations"
    lines = [
        f"# Results: {results['folder']}",
        "",
        f"Final return: the {final} of each run, acting by the run's deterministic rule (eval_action); "
        "sampled: the same for the stochastic return (eval_return_sample); mean ± std over seeds (numpy std, "
        "ddof=0). Best: the highest point of the mean-over-seeds learning curve. Score: the final return "
        "normalised per task (line under each task's heading).",
        "",
    ]
    lines += [
        f"Still being trained ({holder}): {path}; its rows so far are reported."
        for path, holder in results["in_training"].items()
    ]
    lines += [
        f"Incomplete: the last row of {path} was cut off mid-write and is left out."
        for path in results["incomplete_last_rows"]
    ]
    if results["in_training"] or results["incomplete_last_rows"]:
        lines.append("")
    figures = results["figures"]
    for task, entry in results["tasks"].items():
        variants = entry["variants"]
        lines += [
            f"## {task}",
            "",
            f"Score normalisation: {entry['normalization']}.",
            "",
            *table_head(f"| variant | {return_header(variants)} | seeds | steps | score |"),
        ]
        for variant, v in variants.items():
            lines.append(
                f"| {variant} | {return_cells(v, variants)} | {len(v['seeds'])} | {_steps(v['env_steps'])} | "
                f"{'–' if v['score_mean'] is None else format(v['score_mean'], '.3f')} |"
            )
        lines += ["", f"![learning curves]({figures['curves'][task]})", ""]
        for f in (f for f in figures["usage"] if f["task"] == task):
            lines += [f"![usage {f['variant']}]({f['png']})", ""]
        for f in (f for f in figures["episodes"] if f["task"] == task):
            if f["run"] is None:
                lines += [f"{f['variant']}: no finished run (no saved parameters), no episode figure.", ""]
                continue
            lines += [
                f"Episode of {f['run']} ({f['steps']} agent steps, return {f['return']:.1f}):",
                "",
                f"![episode {f['variant']}]({f['png']})",
                "",
            ]
            if "tsne_png" in f:
                lines += [f"![t-SNE {f['variant']}]({f['tsne_png']})", ""]
    lines += [
        "## Aggregate over tasks",
        "",
        f"Normalised scores of the tasks that have a normalisation; IQM over all runs, median and mean of the "
        f"per-task means; 95% stratified-bootstrap confidence intervals (seeded, {results['bootstrap_reps']} "
        "replications).",
        "",
    ]
    if not results["aggregate"]:
        return "\n".join(lines + ["No task has a normalisation: give one with `--normalise TASK=LOW,HIGH`."]) + "\n"
    lines += table_head("| variant | tasks | runs | IQM [95% CI] | median [95% CI] | mean [95% CI] |")
    for variant, a in results["aggregate"].items():
        cells = [f"{a[s]:.3f} [{a[s + '_low']:.3f}, {a[s + '_high']:.3f}]" for s in ("iqm", "median", "mean")]
        lines.append(f"| {variant} | {a['tasks']} | {a['runs']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def add_arguments(parser) -> None:
    """The arguments of ``hmp report``."""
    parser.add_argument(
        "folder",
        help="a sweep folder (TASK/VARIANT/seed_S/), a folder of seed_* runs, one run, or "
        "a study file (*.toml, hmp/analysis/study.py: several sweeps as the paper's "
        "figures)",
    )
    parser.add_argument(
        "--out", help=f"report folder (default FOLDER/{REPORT}; for a study file, the file's path without .toml)"
    )
    parser.add_argument(
        "--episode-variant",
        metavar="NAME",
        help="draw the episode figures for this variant only (default: every mixture variant; "
        "a study file names its own)",
    )
    parser.add_argument("--no-tsne", action="store_true", help="skip the t-SNE figures (a study draws none)")
    parser.add_argument(
        "--runs",
        metavar="FOLDER",
        help="a study file's sweeps read from this runs folder, or from "
        "its report's record.json, instead of the file's runs",
    )
    parser.add_argument(
        "--last-k", type=int, default=1, help="final return = mean of the last K evaluations of a run (default 1)"
    )
    parser.add_argument(
        "--normalise",
        action="append",
        default=[],
        metavar="TASK=LOW,HIGH",
        help="normalise TASK's returns for the aggregates as (return - LOW) / (HIGH - LOW), e.g. "
        "gym:Pendulum-v1=-1500,0 (default: the known maximum of dmc and anymal tasks, else the "
        "best variant's mean final return where it is > 0; a task with neither stays out)",
    )


def require_extras() -> None:
    """One line naming the pip install when a library of the report is missing."""
    from hmp.extras import require

    for module in ("pandas", "matplotlib", "rliable", "arch", "sklearn"):
        require(module, "report", "the report")


def main(args) -> int:
    """``hmp report FOLDER``: write the report and print the path of results.md."""
    require_extras()
    if args.runs is not None:
        raise ValueError("--runs applies to a study file; a sweep folder is read where it is")
    print(
        write_report(
            args.folder,
            args.out,
            args.episode_variant,
            tsne=not args.no_tsne,
            last_k=args.last_k,
            normalise=args.normalise,
        )
    )
    return 0
