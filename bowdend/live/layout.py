"""The Foxglove layout of the live view and of a recorded log: built from the axes' names.

Why built: a Foxglove plot names its topic in every path, and a config with several axes has
one tick channel per axis (``/bowdend/<name>/tick``), so one fixed file cannot fit every
config. The one-axis layout is ``config/foxglove-layout.json`` (exactly what :func:`build`
gives for one axis, which a test holds it to); for several axes each axis gets its own
reference-vs-joint, estimates and motor-vs-joint plots, and the tracking error of every axis
shares one plot (one series per axis), so the cables can be compared at a glance.

    bowdend layout -c CONFIG [-o FILE]      # the layout for that config's axes
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from bowdend.live.sink import tick_topic

# one colour per axis in the shared error plot (matplotlib's tab10, as the one-axis plots use)
COLOURS = ("#d62728", "#1f77b4", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
           "#bcbd22", "#17becf")


def _series(topic: str, field: str, label: str, colour: str) -> dict[str, Any]:
    return {"value": f"{topic}.{field}", "enabled": True, "timestampMethod": "receiveTime", "label": label,
            "color": colour}


def _plot(title: str, paths: list[dict], x_path: str | None = None) -> dict[str, Any]:
    panel: dict[str, Any] = {"foxglovePanelTitle": title, "paths": paths, "showXAxisLabels": True,
                             "showYAxisLabels": True, "showLegend": True, "legendDisplay": "floating",
                             "showPlotValuesInLegend": False}
    if x_path is None:
        panel.update(isSynced=True, xAxisVal="timestamp", sidebarDimension=240, followingViewWidth=10)
    else:
        panel.update(isSynced=True, xAxisVal="custom", sidebarDimension=240,
                     xAxisPath={"value": x_path, "enabled": True})
    return panel


def _reference_joint(topic: str, title: str) -> dict[str, Any]:
    return _plot(title, [_series(topic, "reference", "reference θd", "#1f77b4"),
                         _series(topic, "joint_position", "joint θ", "#d62728"),
                         _series(topic, "command", "command v", "#7f7f7f")])


def _estimates(topic: str, title: str) -> dict[str, Any]:
    return _plot(title, [_series(topic, "m", "m̂", "#2ca02c"), _series(topic, "c_r", "ĉ_r", "#ff7f0e"),
                         _series(topic, "c_l", "ĉ_l", "#9467bd")])


def _motor_joint(topic: str, title: str) -> dict[str, Any]:
    return _plot(title, [_series(topic, "joint_position", "joint θ vs motor", "#8c564b")],
                 x_path=f"{topic}.motor_position")


def _timing(topic: str) -> dict[str, Any]:
    return _plot("loop timing (ns)", [_series(topic, "step_ns", "step_ns", "#17becf"),
                                      _series(topic, "wake_late_ns", "wake late", "#bcbd22")])


def _split(direction: str, ids: list[Any], percent: float | None = None) -> Any:
    """A mosaic tree placing ``ids`` side by side (``row``) or stacked (``column``), equal shares."""
    if len(ids) == 1:
        return ids[0]
    head = ids[0]
    share = 100.0 / len(ids) if percent is None else percent
    return {"direction": direction, "splitPercentage": round(share, 1), "first": head,
            "second": _split(direction, ids[1:])}


def _document(panels: dict[str, Any], layout: Any) -> dict[str, Any]:
    return {"configById": panels, "globalVariables": {}, "userNodes": {}, "playbackConfig": {"speed": 1},
            "layout": layout}


def build(names: list[str] | None = None) -> dict[str, Any]:
    """The layout for the axes ``names`` of a config with several (None: one axis, /bowdend/tick)."""
    if names is None:
        topic = tick_topic("axis0", False)
        panels = {"Plot!reference_joint": _reference_joint(topic, "reference vs joint (rad)"),
                  "Plot!error": _plot("tracking error (rad)", [_series(topic, "error", "θ − θd", "#d62728")]),
                  "Plot!estimates": _estimates(topic, "estimates"),
                  "Plot!motor_joint": _motor_joint(topic, "motor vs joint (rad)"),
                  "Plot!timing": _timing(topic)}
        left = {"direction": "column", "splitPercentage": 50, "first": "Plot!reference_joint",
                "second": {"direction": "column", "splitPercentage": 50, "first": "Plot!error",
                           "second": "Plot!estimates"}}
        right = {"direction": "column", "splitPercentage": 65, "first": "Plot!motor_joint", "second": "Plot!timing"}
        return _document(panels, {"direction": "row", "splitPercentage": 62, "first": left, "second": right})
    if not names or len(set(names)) != len(names):
        raise ValueError("the axes' names, each once")
    topics = {n: tick_topic(n, True) for n in names}
    panels: dict[str, Any] = {}
    columns = []
    for n in names:             # a column per axis: its reference, estimates, motor vs joint
        t = topics[n]
        ids = [f"Plot!{n}_reference_joint", f"Plot!{n}_estimates", f"Plot!{n}_motor_joint"]
        panels[ids[0]] = _reference_joint(t, f"{n}: reference vs joint (rad)")
        panels[ids[1]] = _estimates(t, f"{n}: estimates")
        panels[ids[2]] = _motor_joint(t, f"{n}: motor vs joint (rad)")
        columns.append(_split("column", ids, 50))
    panels["Plot!error"] = _plot("tracking error (rad)", [
        _series(topics[n], "error", f"{n} θ − θd", COLOURS[i % len(COLOURS)]) for i, n in enumerate(names)])
    panels["Plot!timing"] = _timing(topics[names[0]])     # one loop: every axis's record has the same step_ns
    shared = {"direction": "column", "splitPercentage": 65, "first": "Plot!error", "second": "Plot!timing"}
    layout = {"direction": "row", "splitPercentage": round(100.0 * len(names) / (len(names) + 1), 1),
              "first": _split("row", columns), "second": shared}
    return _document(panels, layout)


def text(layout: dict[str, Any]) -> str:
    """The layout as the committed file spells it (Foxglove → Layouts → Import from file)."""
    return json.dumps(layout, indent=2, ensure_ascii=False) + "\n"


def register(sub: Any) -> None:
    """``bowdend layout [-c CONFIG] [-o FILE]`` (bowdend.cli's COMMAND_MODULES)."""
    p = sub.add_parser("layout", help="write the Foxglove layout for a config's axes (live view and logs)",
                       description="Write the Foxglove layout (Layouts -> Import from file) for a config's axes: "
                                   "one column of plots per axis and the tracking error of every axis in one plot.")
    _arguments(p)
    p.set_defaults(func=_run)


def _arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("-c", "--config", help="YAML config (default: the embedded simulated rig, one axis)")
    ap.add_argument("-o", "--output", help="file to write (default: stdout)")


def _run(args: argparse.Namespace) -> int:
    from bowdend import config
    from bowdend.errors import UsageError
    cfg = config.load(args.config)          # a ConfigError is the CLI's: one line, exit 2
    out = text(build([a.name for a in cfg.axes] if cfg.multi else None))
    if not args.output:
        sys.stdout.write(out)
        return 0
    try:
        with open(args.output, "w", encoding="utf-8") as f:
            f.write(out)
    except OSError as exc:
        raise UsageError(f"cannot write the layout to {args.output}: {exc.strerror or exc}") from None
    print(f"wrote {args.output} (Foxglove layout, {len(cfg.axes)} {'axes' if len(cfg.axes) > 1 else 'axis'})",
          file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m bowdend.live.layout``: the same as ``bowdend layout``."""
    from bowdend.errors import BowdendError
    ap = argparse.ArgumentParser(prog="bowdend layout", description="Write the Foxglove layout for a config's axes.")
    _arguments(ap)
    try:
        return _run(ap.parse_args(argv))
    except BowdendError as exc:
        print(f"bowdend: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
