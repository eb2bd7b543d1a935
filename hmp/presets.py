"""Named mixtures (``--preset``) and spelled-out ones (``--mixture``): the agent a run starts from.

``hmp presets`` lists them; ``docs/CONFIG.md`` describes each.
"""

from __future__ import annotations

import dataclasses
import typing

from hmp.config import AgentConfig, HeadConfig, from_dict
from hmp.overrides import parse_value
from hmp.random_mixture import sample_components

PRESETS: dict[str, tuple[HeadConfig, ...]] = {
    "mpo": (HeadConfig("gaussian", sigma_ini=1.0),),
    "rhpo": tuple(HeadConfig("gaussian", sigma_ini=1.0) for _ in range(4)),
    "hmp-nc": (HeadConfig("gaussian", sigma_ini=0.3), HeadConfig("categorical", n_bins=2)),
    "hmp-nkcd": (
        HeadConfig("gaussian", sigma_ini=1.0),
        HeadConfig("kumaraswamy", c_ini=1.0),
        HeadConfig("categorical", n_bins=5),
        HeadConfig("discrete_gaussian", n_bins=5),
    ),
    # DDPG: a deterministic actor with N(0, 0.2^2) exploration noise (the usual DDPG/TD3 scale).
    "ddpg": (HeadConfig("deterministic", sigma_ini=0.2),),
}
PRESET_POLICY_LOSS = {"ddpg": "ddpg"}  # presets trained with another policy loss than "mpo"


RANDOM_PRESET = "hmp-random"  # k random components (hmp/random_mixture.py), not a fixed PRESETS entry
_RANDOM_OPTIONS = {"seed": 0, "k": 10}  # defaults: the paper's mixtures have 10 random components


def preset(name: str) -> AgentConfig:
    """A named mixture, or ``hmp-random[:seed=S,k=K]``: K components sampled with seed S."""
    if name.partition(":")[0] == RANDOM_PRESET:
        return AgentConfig(components=sample_components(**_random_options(name)))
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose from {', '.join(PRESETS)}, {RANDOM_PRESET}[:seed=S,k=K]")
    return AgentConfig(components=PRESETS[name], policy_loss=PRESET_POLICY_LOSS.get(name, "mpo"))


def _random_options(name: str) -> dict:
    """``"hmp-random:seed=3,k=5"`` -> {"seed": 3, "k": 5}; missing keys take their defaults."""
    _, sep, options = name.partition(":")
    values, given = dict(_RANDOM_OPTIONS), set()
    for option in options.split(",") if sep else ():
        key, eq, text = (part.strip() for part in option.partition("="))
        if not eq or key not in values or key in given or not text.isdecimal():
            raise ValueError(
                f"preset {name!r}: options must be seed=INT,k=INT (each at most once, integers >= 0), got {option!r}"
            )
        given.add(key)
        values[key] = int(text)
    return values


def parse_mixture(tokens: list[str]) -> tuple[HeadConfig, ...]:
    """``["gaussian:sigma_ini=0.3", "categorical:n_bins=2,layers=200x200"]`` -> head configs. A
    list is written with ``x`` between its items (a comma separates options); each key of
    HeadConfig but ``kind`` (given before the colon) at most once."""
    types = typing.get_type_hints(HeadConfig)
    keys = [field.name for field in dataclasses.fields(HeadConfig) if field.name != "kind"]
    heads = []
    for token in tokens:
        kind, _, options = token.partition(":")
        fields = {"kind": kind}
        for option in filter(None, options.split(",")):
            name, sep, text = option.partition("=")
            if not sep:
                raise ValueError(f"mixture component {token!r}: options are key=value (a list: layers=200x200)")
            if name not in keys:
                raise ValueError(f"mixture component {token!r}: unknown key {name!r}; keys: {', '.join(keys)}")
            if name in fields:
                raise ValueError(f"mixture component {token!r}: {name} given twice")
            is_list = typing.get_origin(types[name]) is tuple
            fields[name] = [parse_value(item) for item in text.split("x")] if is_list else parse_value(text)
        head = from_dict(HeadConfig, fields)
        head.validate()
        heads.append(head)
    return tuple(heads)
