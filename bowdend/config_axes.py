"""``axes:``: several cables in one config, each parsed into a complete one-axis Config.

An axis entry holds its ``name``, its devices and reference, and may override the sections
given next to ``axes:`` (``controller``, ``safety``, ``sim``: defaults every axis inherits).
Each axis becomes the one-axis mapping it stands for (the shared sections plus its own, merged
key by key) and goes through the same builder and checks as a one-axis file, so an axis cannot
be looser than a file of its own; its errors name ``axes[i].…``. The single-axis keys at the
top are the shorthand for one axis named ``axis0``; the two forms cannot be mixed.
"""

from __future__ import annotations

import difflib
import re
from dataclasses import dataclass
from typing import Any, Callable

from bowdend.config_build import short
from bowdend.errors import ConfigError

#: The name of the one axis of a config in the one-axis form.
SINGLE = "axis0"
NAME = re.compile(r"[A-Za-z][A-Za-z0-9_-]{0,31}")
MAX_AXES = 32
#: An axis's own sections (and its motor bus, ``can``); the rest of a config is shared.
OWN = ("motor", "joint", "tension", "reference")
INHERITED = ("controller", "safety", "sim")
AXIS_KEYS = ("name", "can") + OWN + INHERITED
#: Keys of the inherited sections that belong to the loop (one clock, one log), not to a cable.
LOOP_KEYS = {
    "safety": frozenset({"max_missed", "missed_window_s", "bus_bitrate", "max_bus_load", "can_error_limit",
                         "send_error_limit"}),
    "sim": frozenset({"enabled", "schedule"}),
}


@dataclass(frozen=True)
class AxisConfig:
    """One cable: its name (the log's ``/bowdend/<name>/…`` channels) and its one-axis Config."""
    name: str
    cfg: Any        # a bowdend.config.Config in the one-axis form


def merge(base: Any, over: Any) -> Any:
    """``over`` on top of ``base``, mapping by mapping; anything else (lists too) replaces."""
    if isinstance(base, dict) and isinstance(over, dict):
        out = dict(base)
        for k, v in over.items():
            out[k] = merge(base[k], v) if k in base else v
        return out
    return over


def axis_mappings(data: dict, source: str) -> list[tuple[str, dict, dict]]:
    """(name, the axis's one-axis mapping, its own entry) for every entry of ``axes:``."""
    mixed = [k for k in OWN if k in data]
    if mixed:
        raise ConfigError(source, mixed[0], "cannot be given next to axes: (put it in each axis, or drop axes: "
                          "for the one-axis form)")
    entries = data["axes"]
    if not isinstance(entries, list) or not entries:
        raise ConfigError(source, "axes", "expected a list of axes (each a mapping with a name)")
    if len(entries) > MAX_AXES:
        raise ConfigError(source, "axes", f"{len(entries)} axes: at most {MAX_AXES} run in one loop")
    shared = {k: v for k, v in data.items() if k != "axes"}
    out: list[tuple[str, dict, dict]] = []
    seen: set[str] = set()
    for i, entry in enumerate(entries):
        where = f"axes[{i}]"
        if not isinstance(entry, dict):
            raise ConfigError(source, where, f"expected a mapping, got {type(entry).__name__}")
        for key in entry:
            if key not in AXIS_KEYS:
                close = difflib.get_close_matches(str(key), AXIS_KEYS, n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else f" (known: {', '.join(AXIS_KEYS)})"
                raise ConfigError(source, f"{where}.{key}", f"unknown key{hint}")
        name = entry.get("name")
        if not isinstance(name, str) or not NAME.fullmatch(name):
            raise ConfigError(source, f"{where}.name", f"{short(name)} is not an axis name: a letter, then up to "
                              "31 letters, digits, '_' or '-' (it names the log channels /bowdend/<name>/…)")
        if name in seen:
            raise ConfigError(source, f"{where}.name", f"{name!r} names two axes")
        seen.add(name)
        for section, keys in LOOP_KEYS.items():
            own = entry.get(section)
            if isinstance(own, dict):
                loop = sorted(k for k in own if k in keys)
                if loop:
                    raise ConfigError(source, f"{where}.{section}.{loop[0]}",
                                      "belongs to the loop, not to one axis: give it at the top level")
        mapping = dict(shared)
        for key, value in entry.items():
            if key != "name":
                mapping[key] = merge(shared[key], value) if key in INHERITED and key in shared else value
        out.append((name, mapping, entry))
    return out


def parse_axes(data: dict, source: str, one: Callable[[dict, str], Any]) -> list[AxisConfig]:
    """Every axis through ``one`` (the one-axis parser: mapping, text → Config); an error in a
    key the axis gave itself names ``axes[i].key``."""
    from bowdend import yamlsafe
    axes = []
    for i, (name, mapping, entry) in enumerate(axis_mappings(data, source)):
        try:
            cfg = one(mapping, yamlsafe.dump(mapping))
        except ConfigError as exc:
            head = exc.key.split(".")[0].split("[")[0]
            if head in entry:
                raise ConfigError(exc.file, f"axes[{i}].{exc.key}", exc.problem) from None
            raise ConfigError(exc.file, exc.key, f"{exc.problem} (axis {name})") from None
        axes.append(AxisConfig(name, cfg))
    return axes
