"""The repository speaks for itself: what it ships (code, docs, results, benchmark figures) names
files inside the repository, never a folder of the machine a result was made on."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# Everything shipped, the tests included (their scratch folders come from pytest's fixtures).
SHIPPED = ["README.md", "pyproject.toml", ".ci", "hmp", "docs", "benchmarks", "examples", "tests"]
TEXT = {".md", ".py", ".json", ".jsonl", ".csv", ".tsv", ".txt", ".toml", ".sh", ""}
# The top-level folders of a machine that hold homes, scratch space or work trees.
MACHINE_FOLDERS = ("home", "tmp", "work", "root", "Users", "mnt")
# An absolute path into one of them, e.g. the folder "runs/code" under the work tree's root.
MACHINE_PATH = re.compile(rf"(?<![\w.~-])/(?:{'|'.join(MACHINE_FOLDERS)})/[\w.+-]")


def shipped_text_files():
    for name in SHIPPED:
        root = REPO / name
        files = [root] if root.is_file() else sorted(p for p in root.rglob("*") if p.is_file())
        for path in files:
            parts = path.relative_to(REPO).parts
            if "__pycache__" in parts or any(part.endswith(".egg-info") for part in parts):
                continue
            if path.suffix in TEXT:
                yield path


def test_the_scan_sees_the_results_and_the_benchmark_figures():
    seen = {p.relative_to(REPO).as_posix() for p in shipped_text_files()}
    assert "docs/results/credit/record.json" in seen
    assert any(name.startswith("benchmarks/results/") and name.endswith(".json") for name in seen)
    for folder in MACHINE_FOLDERS:  # what it must catch, built here so that this file holds none
        assert MACHINE_PATH.search(f'"before": "/{folder}/runs/code"') and MACHINE_PATH.search(f"see /{folder}/x.json")
    assert not MACHINE_PATH.search("docs/results/credit/README.md and runs/credit/x and 1/tmp")


def test_no_shipped_file_names_a_machine_folder():
    found = []
    for path in shipped_text_files():
        for number, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            match = MACHINE_PATH.search(line)
            if match:
                excerpt = line[max(0, match.start() - 30) : match.end() + 30]
                found.append(f"{path.relative_to(REPO)}:{number}: {excerpt}")
    assert not found, "machine paths in shipped files:\n" + "\n".join(found[:20])
