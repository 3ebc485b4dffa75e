"""The axis of a log that replay, compare, verify, what-if and identify look at (issue #19).

A log of an ``axes:`` config has one tick channel per axis (``/bowdend/<name>/tick``) and a
metadata record per axis; ``bowdend.log.load.load(path, axis=NAME)`` gives one axis's ticks
with its metadata merged in, so everything downstream reads one axis as it reads a one-axis
log. What is left for the analysis is here: which axes ``--axis`` selects, the one-axis config
of an axis, the events that concern it, and where a per-axis output file goes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

from bowdend.errors import UsageError
from bowdend.log.schema import TOPIC


def names(path: str | Path, wanted: str | None) -> list[str]:
    """The axes of the log to report, in the log's order: every one, or only ``wanted``
    (a UsageError naming the log's axes when it has no such axis)."""
    from bowdend.log.load import axes
    p = Path(path)
    if not p.is_file():
        raise UsageError(f"{p}: no such file")
    have = axes(p)
    if wanted is None:
        return list(have)
    if wanted not in have:
        raise UsageError(f"{p}: no axis {wanted!r} in this log (its axes: {', '.join(have)})")
    return [wanted]


def is_multi(table: Any) -> bool:
    """Whether the table is one axis of a log of several (its ticks on ``/bowdend/<name>/tick``)."""
    return getattr(table, "topic", TOPIC) != TOPIC


def axis_of(table: Any) -> str | None:
    """The name to pass the channel readers for this table's axis (None: a one-axis log)."""
    return getattr(table, "axis", None) if is_multi(table) else None


def axis_config(cfg: Any, name: str | None) -> Any:
    """The one-axis Config of axis ``name`` of ``cfg`` (a one-axis config: itself)."""
    if not getattr(cfg, "multi", False) or name is None:
        return cfg
    for ax in cfg.axes:
        if ax.name == name:
            return ax.cfg
    raise UsageError(f"the log's config has no axis {name!r} (its axes: {', '.join(a.name for a in cfg.axes)})")


def logged_config(meta: Mapping[str, str], name: str | None, sets: Sequence[str] = ()) -> tuple[Any, Any]:
    """(the log's whole config with ``sets`` applied, the one-axis config of axis ``name`` in
    it): ``--set controller.gamma=…`` on a log of several axes changes every axis,
    ``--set axis.NAME.controller.gamma=…`` that one (as ``bowdend run --set`` does)."""
    from bowdend import config
    whole = config.parse(meta["config"], meta.get("config_source") or "<log config>")
    if sets:
        whole = config.override(whole, list(sets))
    return whole, axis_config(whole, name)


def events_for(events: Sequence[Any], name: str | None) -> list[Any]:
    """The events of axis ``name`` (None: a one-axis log, all of them): those whose detail
    names that axis, and those that name none (they concern the whole loop)."""
    if name is None:
        return list(events)
    out = []
    for ev in events:
        other = ev.detail.get("axis") if isinstance(ev.detail, dict) else None
        if other is None or other == name:
            out.append(ev)
    return out


def output_path(path: str | Path, name: str, several: bool) -> Path:
    """Where the --csv / --plot output of an axis goes: the path given when one axis is
    written, else ``OUT-<axis>.<ext>`` beside it (``run.csv`` → ``run-hip.csv``, ``run-knee.csv``)."""
    p = Path(path)
    return p.with_name(f"{p.stem}-{name}{p.suffix}") if several else p
