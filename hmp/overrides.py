"""Changing a resolved config field by field: the ``--set KEY=VALUE`` grammar, its named profiles,
and the same by keyword from Python (``hmp.train(..., **{"critic.learning_rate": 1e-4})``).

A key is a field's dotted path as ``hmp train --print-config`` prints the config, e.g.
``agent.critic.learning_rate`` or ``agent.components.0.sigma_ini`` (components by index, only those
the preset or mixture made); a path whose first part is not a RunConfig field resolves under
``agent``, so ``critic.learning_rate`` works as well. Items apply in order, later ones winning.
The result is a new RunConfig, not yet validated (``RunConfig.validate`` checks the whole).
"""

from __future__ import annotations

import ast
import dataclasses
from collections.abc import Iterable

from hmp.config import RunConfig, from_dict, to_dict

# Named sets of overrides, applied by ``profile=<name>`` among the overrides (``--set profile=paper``)
# where it stands, so later items win. "paper": the reference MPO's sizes (critic (512, 512, 256),
# batch 256), for a GPU; the defaults are sized for a 2-core CPU.
PROFILES = {"paper": ("critic.layers=[512,512,256]", "learner.batch_size=256")}


def parse_value(text: str):
    """A ``--set`` value: ``true`` / ``false``, ``none`` / ``null``, a Python literal (numbers,
    ``[200,200]``), anything else the string itself."""
    lowered = text.strip().lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    if lowered in ("none", "null"):
        return None
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def parse_items(items: Iterable[str]) -> list[tuple[str, object]]:
    """``--set`` items (``key=value`` text) -> (key, value) pairs, each ``profile=<name>`` replaced by
    its profile's items where it stands."""
    pairs = []
    for item in items:
        key, sep, text = item.partition("=")
        if key.strip() == "profile":
            pairs += parse_items(_profile(text.strip()))
        elif not sep:
            raise ValueError(f"override {item!r} is not of the form key=value")
        else:
            pairs.append((key.strip(), parse_value(text)))
    return pairs


def from_keywords(keywords: dict) -> list[tuple[str, object]]:
    """Keyword overrides -> (key, value) pairs: a key is a dotted path, a dict value stands for the
    paths under its key (``critic={"learning_rate": 1e-4}`` is ``critic.learning_rate=1e-4``), and
    ``profile="paper"`` for its profile's items. Values are Python values, used as they are."""
    pairs = []
    for key, value in keywords.items():
        if key == "profile":
            pairs += parse_items(_profile(value))
        elif isinstance(value, dict):
            pairs += from_keywords({f"{key}.{inner}": v for inner, v in value.items()})
        else:
            pairs.append((key, value))
    return pairs


def _profile(name) -> tuple[str, ...]:
    if name not in PROFILES:
        raise ValueError(f"unknown profile {name!r}; choose from {', '.join(PROFILES)}")
    return PROFILES[name]


def set_paths(config: RunConfig, pairs: Iterable[tuple[str, object]]) -> RunConfig:
    """``config`` with each (key, value) pair set in order; ValueError for a key that names no field
    and for a value of the wrong type (naming the field)."""
    data = to_dict(config)
    for key, value in pairs:
        path = key.split(".")
        if path[0] not in data:
            path = ["agent"] + path
        node = data
        for part in path[:-1]:
            node = _child(node, part, key)
        _child(node, path[-1], key)  # the field exists
        node[int(path[-1]) if isinstance(node, list) else path[-1]] = _plain(value)
    return from_dict(RunConfig, data)


def apply_overrides(config: RunConfig, overrides: Iterable[str]) -> RunConfig:
    """Apply ``--set`` items, e.g. ``agent.critic.learning_rate=1e-4``, ``components.0.sigma_ini=0.5``
    or ``profile=paper`` (PROFILES)."""
    return set_paths(config, parse_items(overrides))


def _child(node, part: str, key: str):
    """The item ``part`` of a config's plain data (a field of a mapping, an index of a list)."""
    if isinstance(node, list) and part.isdigit() and int(part) < len(node):
        return node[int(part)]
    if isinstance(node, dict) and part in node:
        return node[part]
    raise ValueError(f"unknown config key {key}")


def _plain(value):
    """A Python value as config data: a config dataclass as its mapping, tuples as lists."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return to_dict(value)
    if isinstance(value, (list, tuple)):
        return [_plain(item) for item in value]
    return value
