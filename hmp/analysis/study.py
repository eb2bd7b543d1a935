"""A study: several sweeps read together as the paper's figures (``hmp report STUDY.toml``).

A study file (TOML) says which sweep folders make each figure, which variant is the mixture and
which variants it is compared with, and the code version the sweeps ran on:

    title = "The paper's Figures 2, 3, 4 and 7 (row 1)"
    runs = "../../runs/paper-figures"   # the folder holding the sweep folders (relative: to this file)
    commit = "dccfde8"             # the code the sweeps ran on
    queue = "docs/results/scripts/paper-figures.sh"   # optional: the script that ran them

    [commits]                      # optional: sweep -> commit, where one differs from `commit`
    fig2-cheetah = "0123abc"       # (a run's config.json records its own, run_dir.code_version:
                                   # the sweep's line lists those, these are for runs without)

    [[figures]]
    name = "figure-3"              # file stem of its figure
    title = "Figure 3: N+C against its components"
    sweeps = ["fig3-dmc", "fig3-anymal"]
    mixture = "hmp-nc"
    against = ["gaussian-0.3", "categorical-2"]

    [[episodes]]                   # the Figure 2 view: one deterministic episode of a run
    sweep = "fig3-dmc"
    task = "dmc:cartpole-swingup"
    variant = "hmp-nc"
    seed = 0

``write_study`` writes into the output folder:

    <figure>.png                    one panel per task: every variant's mean +- std curve
    usage_<task>_<variant>.png      each mixture variant's selector usage and responsibilities
                                    (..._<figure>.png where another figure drew the same task
                                    and variant from other sweeps)
    episode_<task>_<variant>.png    the Figure 2 view of each [[episodes]] entry
    record.json                     the finished runs' config.json, metrics.csv and finished.json
                                    in one file (record.py), and beside it the [[episodes]] runs'
                                    parameters (<sweep>.<task>.<variant>.seed_<s>.params.msgpack)
    study.md, study.json            per figure: per task a table (final return mean +- std,
                                    sampled, best, seeds finished, steps reached); the mixture
                                    against each compared variant (IQM of normalised scores with
                                    95% CIs, probability of improvement); per sweep its command,
                                    commits and trials finished; per sweep the compute used so far
                                    (runs, env steps, trial-hours)

A sweep folder that does not exist yet is listed as not started, a run that has not written its
first evaluation yet as starting, and a run still training is drawn and tabled with the steps it
has reached; the comparisons use finished runs only (``run_dir.finished``), on the tasks where
both variants have some.

The record is small enough to commit: ``hmp restore OUT/record.json FOLDER`` writes it back into
the queue's runs folder, where it tells ``hmp sweep`` which trials finished (their finished.json),
and ``hmp report STUDY.toml --runs OUT/record.json`` draws the study again from it alone.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import tempfile
from pathlib import Path

import tomllib

MARKDOWN, JSON, RECORD = "study.md", "study.json", "record.json"


@dataclasses.dataclass(frozen=True)
class Figure:
    name: str
    title: str
    sweeps: tuple[str, ...]
    mixture: str
    against: tuple[str, ...]


@dataclasses.dataclass(frozen=True)
class EpisodeView:
    sweep: str
    task: str
    variant: str
    seed: int


@dataclasses.dataclass(frozen=True)
class Study:
    title: str
    runs: Path  # the folder holding the sweep folders
    commit: str
    commits: dict  # sweep -> commit, where it differs from ``commit``
    queue: str | None
    figures: tuple[Figure, ...]
    episodes: tuple[EpisodeView, ...]

    def commit_of(self, sweep: str) -> str:
        return self.commits.get(sweep, self.commit)


def read_study(path, runs=None) -> Study:
    """Parse a study file (module docstring); ValueError, naming the file, for anything malformed.
    ``runs``: a folder read in place of the file's ``runs`` (its record, say)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as error:
        raise ValueError(f"{path} is not a readable study file ({error})") from None
    known = {"title", "runs", "commit", "commits", "queue", "figures", "episodes"}
    if unknown := sorted(set(data) - known):
        raise ValueError(f"{path}: unknown key {unknown[0]!r}; keys: {', '.join(sorted(known))}")

    def table(entry, cls, where, types):
        fields = {f.name for f in dataclasses.fields(cls)}
        if not isinstance(entry, dict) or set(entry) != fields:
            raise ValueError(f"{path}: each {where} needs exactly the keys {', '.join(sorted(fields))}")
        for key, kind in types.items():
            if not isinstance(entry[key], kind) or (kind is list and not all(isinstance(x, str) for x in entry[key])):
                raise ValueError(
                    f"{path}: {where} {key} must be a {'list of strings' if kind is list else kind.__name__}"
                )
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in entry.items()})

    for key in ("title", "runs", "commit"):
        if not isinstance(data.get(key), str):
            raise ValueError(f"{path}: {key} must be a string")
    figures = tuple(
        table(f, Figure, "[[figures]]", {"name": str, "title": str, "sweeps": list, "mixture": str, "against": list})
        for f in data.get("figures", [])
    )
    if not figures:
        raise ValueError(f"{path}: no [[figures]]")
    if len({f.name for f in figures}) < len(figures):
        raise ValueError(f"{path}: two figures share a name")
    episodes = tuple(
        table(e, EpisodeView, "[[episodes]]", {"sweep": str, "task": str, "variant": str, "seed": int})
        for e in data.get("episodes", [])
    )
    commits = data.get("commits", {})
    if not isinstance(commits, dict) or not all(isinstance(v, str) for v in commits.values()):
        raise ValueError(f"{path}: [commits] maps sweep names to commit strings")
    runs = path.parent / data["runs"] if runs is None else Path(runs)
    if not runs.is_dir():  # rather than a report of nothing in place of the last one
        raise ValueError(f"{path}: its runs folder {runs} does not exist")
    return Study(data["title"], runs, data["commit"], commits, data.get("queue"), figures, episodes)


def write_study(
    study_file, out, *, runs=None, last_k: int = 1, reps: int = 10_000, max_steps: int | None = None
) -> Path:
    """Write the study's figures, study.md, study.json and record into ``out`` (staged, so that a
    study that fails writes nothing) and return the path of study.md. ``runs``: a runs folder read
    in place of the file's (as in read_study), or a study's record.json, read restored."""
    from hmp.analysis.record import restore

    with tempfile.TemporaryDirectory(prefix="hmp-study-") as staging:
        stage, source = Path(staging) / "report", runs
        stage.mkdir()
        if runs is not None and Path(runs).is_file():
            runs = Path(staging) / "restored"
            restore(source, runs)
        study = read_study(study_file, runs)
        sweeps, drawn = _Sweeps(study), {}
        results = {
            "title": study.title,
            "runs": str(source or study.runs),
            "commit": study.commit,
            "queue": study.queue,
            "last_k": last_k,
            "bootstrap_reps": reps,
            "figures": [_figure(study, sweeps, figure, stage, last_k, reps, drawn) for figure in study.figures],
            "episodes": _episodes(study, sweeps, stage, max_steps),
            "compute": _compute(study, sweeps),
        }
        (stage / JSON).write_text(json.dumps(results, indent=2))
        (stage / MARKDOWN).write_text(_markdown(results))
        _write_record(study, sweeps, stage / RECORD)
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        if (out / RECORD).is_file():  # this study's record replaces the last one, and the files it named
            for name in json.loads((out / RECORD).read_text()).get("binary", {}).values():
                (out / name).unlink(missing_ok=True)
        for file in stage.iterdir():
            shutil.move(file, out / file.name)
    return out / MARKDOWN


class _Sweeps:
    """A study's sweep folders, each read once: its runs (find_runs; none before its sweep.json or
    its first run, as in a sweep that `--start-before` stopped before its first trial), and the
    metrics of those with an evaluation row (None where there are none)."""

    def __init__(self, study: Study):
        self.study, self._runs, self._metrics = study, {}, {}

    def started(self, name: str) -> bool:
        from hmp.sweep import SWEEP_FILE

        return (self.study.runs / name / SWEEP_FILE).is_file()

    def runs(self, name: str) -> list:
        from hmp import run_dir
        from hmp.analysis.runs import find_runs

        if name not in self._runs:
            folder = self.study.runs / name
            has_runs = self.started(name) and next(folder.rglob(run_dir.CONFIG), None) is not None
            self._runs[name] = find_runs(folder) if has_runs else []
        return self._runs[name]

    def evaluated(self, name: str) -> list:
        return [run for run in self.runs(name) if _evaluated(run.path)]

    def metrics(self, name: str):
        from hmp.analysis.runs import read_metrics

        if name not in self._metrics:
            self._metrics[name] = read_metrics(runs) if (runs := self.evaluated(name)) else None
        return self._metrics[name]


def _write_record(study: Study, sweeps: _Sweeps, path: Path) -> None:
    """The record (record.py): each finished run's config.json, metrics.csv and finished mark
    (made here for runs of commits before the mark), its trial's trial_config.json and its sweep's
    sweep.json; and the [[episodes]] runs' parameters, so that Figure 2 can be drawn from it."""
    from hmp import run_dir
    from hmp.analysis.record import write_record
    from hmp.sweep import SWEEP_FILE, TRIAL_CONFIG

    episodes = {(e.sweep, e.task, e.variant, e.seed) for e in study.episodes}
    files, binary = {}, {}
    for sweep in _sweep_names(study):
        kept = [run for run in sweeps.runs(sweep) if run_dir.finished(run.path)]
        for run in kept:
            config = (run.path / run_dir.CONFIG).read_text()  # a run is found by its config.json
            files[run.path / run_dir.CONFIG] = _portable_config(config, run.path.relative_to(study.runs).as_posix())
            for name in (run_dir.METRICS, run_dir.FINISHED):
                if (run.path / name).is_file():
                    files[run.path / name] = (run.path / name).read_text()
            files.setdefault(run.path / run_dir.FINISHED, run_dir.finished_mark(run.config.steps))
            if (run.path.parent / TRIAL_CONFIG).is_file():
                files[run.path.parent / TRIAL_CONFIG] = (run.path.parent / TRIAL_CONFIG).read_text()
            if (sweep, run.task, run.variant, run.seed) in episodes and (run.path / run_dir.PARAMS).is_file():
                binary[run.path / run_dir.PARAMS] = (run.path / run_dir.PARAMS).read_bytes()
        if kept:
            files[study.runs / sweep / SWEEP_FILE] = (study.runs / sweep / SWEEP_FILE).read_text()
    write_record(study.runs, files, binary, path)


def _portable_config(text: str, out: str) -> str:
    """A run's config.json as the record keeps it: the run's folder (run.out) named inside the runs
    folder, ``out``, not by the path of the machine it ran on."""
    data = json.loads(text)
    if isinstance(data.get("run"), dict) and "out" in data["run"]:
        data["run"]["out"] = out
    return json.dumps(data, indent=2)


def _compute(study: Study, sweeps: _Sweeps) -> list[dict]:
    """Per started sweep, the compute its runs have used so far, finished or not: runs, env steps
    (each run's last evaluation) and trial-hours (a trial's seeds train together in one process:
    the sum over trials of its longest seed's wall_time_s, which counts across resumes)."""
    from hmp import run_dir
    from hmp.analysis.runs import KEYS

    rows = []
    for sweep in _sweep_names(study):
        runs = sweeps.evaluated(sweep)
        if not runs:
            continue
        last = sweeps.metrics(sweep).groupby(KEYS).last()  # [run] its last evaluation row
        hours = last.groupby(level=["task", "variant"])["wall_time_s"].max().sum() / 3600
        rows.append(
            {
                "sweep": sweep,
                "runs": len(runs),
                "runs_finished": sum(run_dir.finished(r.path) for r in runs),
                "env_steps": int(last["env_steps"].sum()),
                "trial_hours": float(hours),
            }
        )
    return rows


def _sweep_names(study: Study) -> list[str]:
    """Every sweep the study reads: its figures' and its [[episodes]]'."""
    return sorted({name for figure in study.figures for name in figure.sweeps} | {e.sweep for e in study.episodes})


def _sweep_record(study: Study, sweeps: _Sweeps, name: str) -> dict:
    """A sweep's provenance and progress: its command, commit and trials finished."""
    from hmp.sweep import SWEEP_FILE, Spec

    record = {"sweep": name, "commit": study.commit_of(name), "started": sweeps.started(name)}
    if record["started"]:
        spec = json.loads((study.runs / name / SWEEP_FILE).read_text())
        spec = Spec(**{k: tuple(v) if isinstance(v, list) else v for k, v in spec.items()})
        record |= {
            "command": spec.command(Path(name)),
            "steps": spec.steps,
            "seeds": list(spec.seeds),
            "trials": len(spec.tasks) * max(len(spec.variants), 1),
        }
    return record


def _figure(study: Study, sweeps: _Sweeps, figure: Figure, out: Path, last_k: int, reps: int, drawn: dict) -> dict:
    """One figure's panels, task tables, comparisons and sweep records.

    ``drawn``, shared by the study's figures: usage figure name -> the sweeps it was drawn from.
    A task and variant drawn again from the same sweeps keeps its name; drawn from other sweeps
    (the same variant run again), its figure is named ``..._<figure>.png`` so neither overwrites
    the other."""
    import pandas as pd

    from hmp import run_dir
    from hmp.analysis.curves import plot_panels
    from hmp.analysis.report import task_summaries
    from hmp.analysis.runs import by_variant
    from hmp.analysis.scores import final_returns, known_maxima, normalize
    from hmp.analysis.usage import plot_usage, usage_stem

    records = [_sweep_record(study, sweeps, name) for name in figure.sweeps]
    started = [s for s in records if s["started"]]
    for s in started:  # a run that has just started has no evaluation row yet: counted, not read
        s["runs_starting"] = len(sweeps.runs(s["sweep"])) - len(sweeps.evaluated(s["sweep"]))
        s["run_commits"] = sorted(
            {_commit(code, s["commit"]) for r in sweeps.runs(s["sweep"]) for code in (r.code, *r.resumed)}
        )
    runs = [run for s in started for run in sweeps.evaluated(s["sweep"])]
    entry = {
        "name": figure.name,
        "title": figure.title,
        "mixture": figure.mixture,
        "against": list(figure.against),
        "sweeps": records,
        "tasks": {},
        "comparisons": [],
        "png": None,
        "usage": [],
    }
    if not runs:
        return entry
    finished = {(r.task, r.variant, r.seed) for r in runs if run_dir.finished(r.path)}
    for s in started:
        s["trials_finished"] = sum(
            all((task, variant, seed) in finished for seed in s["seeds"])  # the sweep's
            for task, variant in by_variant(sweeps.runs(s["sweep"]))
        )  # seeds, not those here
    metrics = pd.concat([m for s in started if (m := sweeps.metrics(s["sweep"])) is not None], ignore_index=True)
    maxima = known_maxima(runs)
    scores, basis = normalize(final_returns(metrics, last_k), maxima)
    order = [figure.mixture, *figure.against]
    for task, variants in task_summaries(metrics, scores, last_k).items():
        variants = {
            v: variants[v] for v in sorted(variants, key=lambda v: (order.index(v) if v in order else len(order), v))
        }
        for variant, summary in variants.items():
            summary["seeds_finished"] = sum((task, variant, s) in finished for s in summary["seeds"])
            summary["target_steps"] = max(r.config.steps for r in runs if (r.task, r.variant) == (task, variant))
        entry["tasks"][task] = {"normalization": basis[task], "variants": variants}
    entry["png"] = plot_panels(metrics, out / f"{figure.name}.png", figure.title, order).name
    sources: dict[tuple[str, str], set[str]] = {}
    for s in started:
        for run in sweeps.evaluated(s["sweep"]):
            sources.setdefault((run.task, run.variant), set()).add(s["sweep"])
    suffixes = {
        key: f"_{run_dir.slug(figure.name)}"
        for key, names in sources.items()
        if drawn.setdefault(usage_stem(*key), frozenset(names)) != frozenset(names)
    }
    entry["usage"] = [
        {"task": task, "variant": variant, "png": path.name}
        for (task, variant), path in plot_usage(metrics, runs, out, suffixes).items()
    ]
    done = metrics[[key in finished for key in zip(metrics["task"], metrics["variant"], metrics["seed"])]]
    if not done.empty:
        done_scores, _ = normalize(final_returns(done, last_k), maxima)
        entry["comparisons"] = [_compare(done_scores, figure.mixture, other, reps) for other in figure.against]
    return entry


def _commit(code: dict, declared: str) -> str:
    """The commit a run recorded (marked +modified where hmp/ differed from it), else the study's."""
    if not code.get("commit"):
        return declared
    return code["commit"] + ("+modified" if code.get("modified") else "")


def _evaluated(run: Path) -> bool:
    """Whether a run's metrics.csv holds an evaluation row (a header and at least one whole row)."""
    from hmp import run_dir

    path = run / run_dir.METRICS
    return path.is_file() and path.read_text().count("\n") >= 2


def _compare(scores, mixture: str, other: str, reps: int) -> dict:
    """The mixture against ``other`` on the tasks where both have finished runs: each one's IQM
    with its 95% CI (aggregate.py) and the probability of improvement P(mixture > other)."""
    from hmp.analysis.aggregate import aggregate, improvement

    pair = scores[scores["variant"].isin([mixture, other])].dropna(subset=["score"])  # tasks with a normalisation
    tasks = sorted(set(pair.loc[pair["variant"] == mixture, "task"]) & set(pair.loc[pair["variant"] == other, "task"]))
    result = {"mixture": mixture, "other": other, "tasks": tasks}
    if not tasks:
        return result
    pair = pair[pair["task"].isin(tasks)]
    table = aggregate(pair, reps)
    for name, variant in (("mixture_iqm", mixture), ("other_iqm", other)):
        row = table.loc[variant]
        result[name] = {
            "runs": int(row["runs"]),
            "iqm": float(row["iqm"]),
            "iqm_low": float(row["iqm_low"]),
            "iqm_high": float(row["iqm_high"]),
        }
    result["improvement"] = improvement(pair, mixture, other, reps)
    return result


def _episodes(study: Study, sweeps: _Sweeps, out: Path, max_steps) -> list[dict]:
    """The Figure 2 view of each [[episodes]] entry whose run has finished."""
    from hmp import run_dir
    from hmp.analysis.report import episode_figures

    chosen, missing = {}, []
    for view in study.episodes:
        run = next(
            (r for r in sweeps.runs(view.sweep) if (r.task, r.variant, r.seed) == (view.task, view.variant, view.seed)),
            None,
        )
        if run is not None and (run.path / run_dir.PARAMS).is_file():
            chosen[view.task, view.variant] = run
        else:
            missing.append(
                {"task": view.task, "variant": view.variant, "run": None, "sweep": view.sweep, "seed": view.seed}
            )
    return episode_figures(chosen, study.runs, out, tsne=False, tsne_episodes=1, max_steps=max_steps) + missing


def _markdown(results: dict) -> str:
    from hmp.analysis.report import return_cells, return_header, table_head

    k = results["last_k"]
    final = "final evaluation" if k == 1 else f"mean of the last {k} evaluations"
    lines = [
        f"# {results['title']}",
        "",
        f"Runs under `{results['runs']}`, code at commit `{results['commit']}` unless a sweep's line says "
        f"otherwise" + (f"; run by `{results['queue']}`" if results["queue"] else "") + ".",
        "",
        f"Final return: the {final} of each run by its deterministic rule (eval_action); sampled: the same for "
        "eval_return_sample; mean ± std over the seeds there are (ddof=0). Best: the highest point of the "
        "mean-over-seeds curve. Finished: seeds that reached their step count; a row with fewer is still "
        "training, at the steps shown. Comparisons use finished runs only: the IQM of normalised scores "
        f"(dmc and anymal: return / 1000; others: / the best variant's mean) with 95% stratified-bootstrap "
        f"CIs ({results['bootstrap_reps']} replications, seeded), and the probability that a run of the "
        "mixture beats a run of the other variant on the same task, averaged over tasks.",
        "",
    ]
    for figure in results["figures"]:
        lines += [f"## {figure['title']}", ""]
        lines += table_head("| sweep | commit | trials finished | command |")
        for s in figure["sweeps"]:
            if s["started"]:
                n = s.get("runs_starting", 0)
                starting = f" ({n} run{'s' if n > 1 else ''} starting)" if n else ""
                commits = ", ".join(f"`{c}`" for c in s.get("run_commits") or [s["commit"]])
                lines.append(
                    f"| {s['sweep']} | {commits} | {s.get('trials_finished', 0)} of {s['trials']}"
                    f"{starting} | `{s['command']}` |"
                )
            else:
                lines.append(f"| {s['sweep']} | `{s['commit']}` | not started | |")
        lines.append("")
        if figure["png"] is None:
            lines += ["No runs yet.", ""]
            continue
        lines += [f"![{figure['name']}]({figure['png']})", ""]
        for task, entry in figure["tasks"].items():
            variants = entry["variants"]
            lines += [
                f"### {task}",
                "",
                f"Score normalisation: {entry['normalization']}.",
                "",
                *table_head(f"| variant | {return_header(variants)} | finished | steps |"),
            ]
            for variant, v in variants.items():
                steps = min(min(v["env_steps"]), v["target_steps"])
                lines.append(
                    f"| {variant} | {return_cells(v, variants)} | {v['seeds_finished']} of {len(v['seeds'])} | "
                    f"{steps} of {v['target_steps']} |"
                )
            lines.append("")
            for u in (u for u in figure["usage"] if u["task"] == task):
                lines += [f"![usage {u['variant']}]({u['png']})", ""]
        lines += [
            f"### {figure['mixture']} against each variant (finished runs)",
            "",
            *table_head(
                "| against | tasks | runs | IQM mixture [95% CI] | IQM other [95% CI] | P(mixture > other) [95% CI] |"
            ),
        ]
        for c in figure["comparisons"] or [{"other": o, "tasks": []} for o in figure["against"]]:
            if not c["tasks"]:
                lines.append(f"| {c['other']} | none with finished runs of both | | | | |")
                continue
            m, o, p = c["mixture_iqm"], c["other_iqm"], c["improvement"]
            lines.append(
                f"| {c['other']} | {', '.join(c['tasks'])} | {m['runs']} / {o['runs']} | "
                f"{m['iqm']:.3f} [{m['iqm_low']:.3f}, {m['iqm_high']:.3f}] | "
                f"{o['iqm']:.3f} [{o['iqm_low']:.3f}, {o['iqm_high']:.3f}] | "
                f"{p['point']:.2f} [{p['low']:.2f}, {p['high']:.2f}] |"
            )
        lines.append("")
    if results["compute"]:
        rows = results["compute"]
        lines += [
            "## Compute so far",
            "",
            "Every run with an evaluation row, finished or not. Env steps: each run's last evaluation; "
            "trial-hours: the sum over trials of the longest seed's wall_time_s (a trial's seeds train "
            "together in one process; runs side by side each count their own hours).",
            "",
            *table_head("| sweep | runs (finished) | env steps | trial-hours |"),
        ]
        lines += [
            f"| {r['sweep']} | {r['runs']} ({r['runs_finished']}) | {r['env_steps']:,} | {r['trial_hours']:.2f} |"
            for r in rows
        ]
        lines += [
            f"| all | {sum(r['runs'] for r in rows)} ({sum(r['runs_finished'] for r in rows)}) | "
            f"{sum(r['env_steps'] for r in rows):,} | {sum(r['trial_hours'] for r in rows):.2f} |",
            "",
        ]
    if results["episodes"]:
        lines += ["## Figure 2: one deterministic episode", ""]
        for e in results["episodes"]:
            if e["run"] is None:
                lines += [f"{e['variant']} on {e['task']}, seed {e['seed']} ({e['sweep']}): not finished yet.", ""]
            else:
                lines += [
                    f"{e['run']} ({e['steps']} agent steps, return {e['return']:.1f}):",
                    "",
                    f"![episode {e['variant']} {e['task']}]({e['png']})",
                    "",
                ]
    return "\n".join(lines) + "\n"


def main(args) -> int:
    """``hmp report STUDY.toml`` (the arguments of report.add_arguments): write the study and print
    the path of study.md."""
    from hmp.analysis.report import require_extras

    require_extras()
    if args.episode_variant is not None:
        raise ValueError("--episode-variant applies to a sweep folder; a study file lists its [[episodes]]")
    if args.normalise:
        raise ValueError("--normalise applies to a sweep or run folder")
    print(write_study(args.folder, args.out or args.folder.removesuffix(".toml"), runs=args.runs, last_k=args.last_k))
    return 0
