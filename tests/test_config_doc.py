"""docs/CONFIG.md documents every configuration field with its current default.

Walks the dataclasses of hmp.config from RunConfig (HeadConfig through AgentConfig.components),
and checks each field's dotted path has a row in one of the doc's field tables whose default cell
is the value ``to_dict(RunConfig())`` holds, written as JSON (what ``hmp train --print-config``
prints). A field added, removed or given a new default without the doc fails here.
"""

from __future__ import annotations

import dataclasses
import json
import re
import typing
from pathlib import Path

import pytest

from hmp import config as hmp_config
from hmp import overrides as hmp_overrides
from hmp import presets as hmp_presets

DOC = Path(__file__).resolve().parents[1] / "docs" / "CONFIG.md"
HEADER = ["field", "default", "meaning", "paper symbol"]
COMPONENT = "<i>"  # how the doc writes the index of agent.components


def _cells(line: str) -> list[str]:
    """A markdown table row -> its cells, split at unescaped pipes."""
    inner = line.strip()
    assert inner.startswith("|") and inner.endswith("|"), line
    return [cell.strip() for cell in re.split(r"(?<!\\)\|", inner[1:-1])]


def _unquote(cell: str) -> str:
    """`` `x` `` -> ``x``; the cell must be one code span."""
    match = re.fullmatch(r"`([^`]*)`", cell)
    return match.group(1) if match else cell


def field_rows(text: str) -> dict[str, list[str]]:
    """{dotted path: row cells} of every table whose header is HEADER (duplicates are an error)."""
    rows: dict[str, list[str]] = {}
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        if lines[i].lstrip().startswith("|") and [c.lower() for c in _cells(lines[i])] == HEADER:
            i += 2  # header and separator
            while i < len(lines) and lines[i].lstrip().startswith("|"):
                cells = _cells(lines[i])
                assert len(cells) == len(HEADER), f"row with {len(cells)} cells: {lines[i]}"
                path = _unquote(cells[0])
                assert path not in rows, f"{path} has two rows in {DOC.name}"
                rows[path] = cells
                i += 1
        else:
            i += 1
    return rows


def expected_fields() -> dict[str, str]:
    """{dotted path: default as JSON text} for every leaf field reachable from RunConfig, plus
    ``agent.components`` itself (as ``[HeadConfig(), ...]``)."""
    defaults = hmp_config.to_dict(hmp_config.RunConfig())
    expected: dict[str, str] = {}
    seen: set[type] = set()

    def walk(cls: type, values: dict, prefix: str) -> None:
        seen.add(cls)
        hints = typing.get_type_hints(cls)
        for field in dataclasses.fields(cls):
            tp, value, path = hints[field.name], values[field.name], prefix + field.name
            args = typing.get_args(tp)
            if dataclasses.is_dataclass(tp):
                walk(tp, value, path + ".")
            elif typing.get_origin(tp) is tuple and args and dataclasses.is_dataclass(args[0]):
                head_cls = args[0]
                head_default = hmp_config.to_dict(head_cls())
                # The doc states the default list as N plain HeadConfig(); anything else needs a new row text.
                assert all(v == head_default for v in value), f"{path} default is not plain {head_cls.__name__}()s"
                expected[path] = "[" + ", ".join(f"{head_cls.__name__}()" for _ in value) + "]"
                walk(head_cls, value[0] if value else head_default, f"{path}.{COMPONENT}.")
            else:
                expected[path] = json.dumps(value)

    walk(hmp_config.RunConfig, defaults, "")
    # Every config dataclass was reached (a new one hanging off RunConfig is walked too).
    assert {
        "RunConfig",
        "AgentConfig",
        "HeadConfig",
        "SelectorConfig",
        "MPOConfig",
        "CriticConfig",
        "LearnerConfig",
    } <= {c.__name__ for c in seen}
    return expected


@pytest.fixture(scope="module")
def doc() -> str:
    return DOC.read_text()


def test_walk_covers_every_field():
    fields = expected_fields()
    assert fields["agent.mpo.epsilon_mean"] == json.dumps(hmp_config.MPOConfig().epsilon_mean)
    assert f"agent.components.{COMPONENT}.sigma_ini" in fields
    assert fields["out"] == "null"
    total = sum(
        len(dataclasses.fields(c))
        for c in (
            hmp_config.RunConfig,
            hmp_config.AgentConfig,
            hmp_config.HeadConfig,
            hmp_config.SelectorConfig,
            hmp_config.MPOConfig,
            hmp_config.CriticConfig,
            hmp_config.LearnerConfig,
        )
    )
    nested = 5  # RunConfig.agent, AgentConfig.selector / mpo / critic / learner: no row of their own
    assert len(fields) == total - nested


def test_every_field_documented_with_its_default(doc):
    rows = field_rows(doc)
    missing = [path for path in expected_fields() if path not in rows]
    assert not missing, f"fields without a row in docs/CONFIG.md: {missing}"
    wrong = {
        path: (_unquote(rows[path][1]), default)
        for path, default in expected_fields().items()
        if _unquote(rows[path][1]) != default
    }
    assert not wrong, f"docs/CONFIG.md defaults differ from hmp.config (doc, code): {wrong}"
    empty = [path for path in expected_fields() if not rows[path][2] or not rows[path][3]]
    assert not empty, f"rows without meaning or paper-symbol text: {empty}"


def test_no_stale_rows(doc):
    stale = sorted(set(field_rows(doc)) - set(expected_fields()))
    assert not stale, f"docs/CONFIG.md documents fields hmp.config does not have: {stale}"


def test_one_table_per_dataclass(doc):
    headings = [line for line in doc.splitlines() if line.startswith("## ")]
    for name in (
        "RunConfig",
        "AgentConfig",
        "HeadConfig",
        "SelectorConfig",
        "MPOConfig",
        "CriticConfig",
        "LearnerConfig",
    ):
        assert any(h[3:].split()[0] == name for h in headings), f"no '## {name}' section"


def test_presets_listed(doc):
    for name in hmp_presets.PRESETS:
        assert f"`{name}`" in doc, f"preset {name} not in docs/CONFIG.md"
    assert hmp_presets.RANDOM_PRESET in doc
    assert "--mixture" in doc and "--config" in doc


def test_documented_paths_are_settable():
    """Every documented path (component index 0) and its agent-less short form is accepted by --set."""
    base = hmp_config.RunConfig()
    for path, default in expected_fields().items():
        if path == "agent.components":
            continue
        value = json.loads(default)
        text = (
            "none"
            if value is None
            else (
                "true"
                if value is True
                else "false"
                if value is False
                else repr(value)
                if not isinstance(value, str)
                else value
            )
        )
        full = path.replace(COMPONENT, "0")
        for key in (full, full.removeprefix("agent.")):
            assert hmp_overrides.apply_overrides(base, [f"{key}={text}"]) == base, key
