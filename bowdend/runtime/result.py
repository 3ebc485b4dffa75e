"""What one run leaves behind: its result summary, and its log's file name and metadata.

Kept apart from the loop (bowdend.runtime.daemon) because the CLI, the service, replay and the
benches read these without running anything.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, Sequence

from bowdend.config import Config
from bowdend.control.backlash import Backlash
from bowdend.control.metrics import ErrorSummary
from bowdend.errors import EXIT_FAULT, EXIT_OK, EXIT_UNCONFIRMED
from bowdend.log.metadata import AXIS_KEYS, written

NAN = math.nan


@dataclass
class RunResult:
    ticks: int = 0
    running_ticks: int = 0
    prepared_ticks: int = 0     # RUNNING ticks whose step was computed in the spin (loop.prepare)
    missed: int = 0
    errors: ErrorSummary | None = None
    estimates: Backlash | None = None
    log_path: str | None = None
    fault: str | None = None
    fault_axis: str | None = None   # the axis whose fault stopped the run (several axes)
    stop_reason: str = ""
    drive_idle: bool = False
    malformed: dict[str, int] = field(default_factory=dict)
    bus_errors: dict[str, int] = field(default_factory=dict)
    unknown_frames: int = 0
    send_errors: int = 0
    receive_errors: int = 0
    frames_received: int = 0
    frames_handled: int = 0
    rate_hz: float = NAN        # loop.rate_hz of the run
    step_ns_p50: float = NAN
    step_ns_p99: float = NAN
    wake_late_ns_p50: float = NAN
    wake_late_ns_p99: float = NAN
    realtime_applied: list[str] = field(default_factory=list)
    realtime_refused: list[str] = field(default_factory=list)
    log_dropped: int = 0
    log_files: list[str] = field(default_factory=list)
    log_error: str | None = None

    commanded: bool = False     # a position was ever sent to the drive (then its stop must be confirmed)
    reference: str = ""         # the reference kind (at the end, after any change)
    setpoints: dict[str, Any] = field(default_factory=dict)   # a stream's counters (bowdend.runtime.inputs)
    changes: list[dict] = field(default_factory=list)         # changes made at run time: tick, key, old, new
    delay: dict[str, Any] = field(default_factory=dict)       # the preview and its estimate (Axis.delay)
    # Several axes: one dict per axis (name, errors, estimates, delay, reference, setpoints,
    # fault); the one-axis fields above are then the first axis's. Empty for a one-axis run.
    axes: list[dict[str, Any]] = field(default_factory=list)

    @property
    def exit_code(self) -> int:
        """0 clean stop; 1 fault, the drive confirmed safe; 3 the drive was commanded and its
        stop could not be confirmed (it may still hold a position: check the rig)."""
        if self.commanded and not self.drive_idle:
            return EXIT_UNCONFIRMED
        return EXIT_FAULT if self.fault else EXIT_OK

    def as_dict(self) -> dict:
        d = asdict(self)
        d["errors"] = self.errors.as_dict() if self.errors else None
        d["estimates"] = self.estimates._asdict() if self.estimates else None
        d["exit_code"] = self.exit_code
        if not self.axes:
            del d["axes"]           # a one-axis run's JSON as before
        return d


def expand_log_path(template: str, now: datetime | None = None) -> Path:
    now = now or datetime.now()
    return Path(template.replace("{time}", now.strftime("%Y%m%d-%H%M%S")))


def retention_glob(template: str) -> str:
    """The files log.keep_mb may delete: this template's runs and their rotated parts."""
    if "{time}" in template:
        return template.replace("{time}", "*")
    root, ext = os.path.splitext(template)
    return f"{root}*{ext}"


def log_metadata(cfg: Config, controller: Any) -> dict[str, str]:
    """The log's metadata for this run (bowdend.log.metadata.written): ``controller`` is a
    modes.Controller or, for the adaptive family, its ControllerParams."""
    params = getattr(controller, "params", controller)
    mode = getattr(controller, "mode", None) or params.mode.value
    return written(config_text=cfg.text, config_source=cfg.source, period_s=cfg.period_s, mode=mode,
                   params=params, feedback=getattr(controller, "feedback", None),
                   lag=getattr(controller, "lag_params", None), lag_gamma=getattr(controller, "lag_gamma", 0.0))


def log_metadata_axes(cfg: Config, axes: Sequence[tuple[str, Any]], multi: bool
                      ) -> tuple[dict[str, str], dict[str, dict[str, str]]]:
    """(the ``bowdend`` record, {axis name: its ``bowdend/axis/<name>`` record}) of a run of the
    ``(name, controller)`` pairs ``axes``, in order. One axis of a one-axis config (``multi``
    False): :func:`log_metadata`'s record and no per-axis ones, as every log before several axes.
    Several: the run's keys and ``axes`` (JSON list of the names) in the main record, each axis's
    controller keys (metadata.AXIS_KEYS) in its own."""
    if not multi:
        if len(axes) != 1:
            raise ValueError(f"a one-axis config has one axis, got {len(axes)}")
        return log_metadata(cfg, axes[0][1]), {}
    main: dict[str, str] = {}
    per_axis: dict[str, dict[str, str]] = {}
    for name, controller in axes:
        meta = log_metadata(cfg, controller)
        per_axis[name] = {k: v for k, v in meta.items() if k in AXIS_KEYS}
        main = main or {k: v for k, v in meta.items() if k not in AXIS_KEYS}
    main["axes"] = json.dumps([name for name, _ in axes])
    return main, per_axis


def plugin_metadata(cfg: Config) -> dict[str, str]:
    """``plugins``: which installed package and version provided each protocol the run used
    that bowdend does not ship (JSON ``{"<axis>.<role>": "plugin 'x' (dist version, group =
    module:Class)"}``), so a log says which driver code ran; nothing for built-in protocols."""
    from bowdend.drivers import registry
    found: dict[str, str] = {}
    for ax in cfg.axes:
        c = ax.cfg
        roles = [("motor", registry.MOTORS, c.motor.protocol), ("joint", registry.ENCODERS, c.joint.protocol)]
        if c.tension.protocol is not None:
            roles.append(("tension", registry.SENSORS, c.tension.protocol))
        for role, table, name in roles:
            if name not in table:
                found[f"{ax.name}.{role}"] = registry.origin(table, name)
            sim = registry.SIM_OF[table.group]
            if cfg.sim.enabled and name not in sim:          # the simulated node came from a plugin too
                found[f"{ax.name}.sim_{role}"] = registry.origin(sim, name)
    return {"plugins": json.dumps(found, sort_keys=True)} if found else {}


def controller_detail(controller: Any) -> dict[str, str]:
    """The controller's metadata keys after a run-time change (the /bowdend/event detail):
    what ``replay --verify`` switches to at that tick. An inactive feedback is spelled ""."""
    params = getattr(controller, "params", controller)
    mode = getattr(controller, "mode", None) or params.mode.value
    meta = written(config_text="", config_source="", period_s=0.0, mode=mode, params=params,
                   feedback=getattr(controller, "feedback", None), lag=getattr(controller, "lag_params", None),
                   lag_gamma=getattr(controller, "lag_gamma", 0.0))
    return {"controller_mode": meta["controller_mode"], "controller": meta["controller"],
            "controller_feedback": meta.get("controller_feedback", ""),
            "controller_lag": meta.get("controller_lag", "")}
