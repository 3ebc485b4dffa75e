"""The log's ``bowdend`` metadata record: what the daemon writes and what replay, compare,
verify and what-if read back, in one place so the two sides cannot drift apart.

Keys (all values are strings, as MCAP metadata wants):

``version``            the bowdend that wrote the log
``config``             the run's configuration text, ``config_source`` where it came from
``controller_mode``    the mode (``adaptive``, ``hysteresis``, ``bouc-wen``, ...)
``controller``         JSON of the mode's params dataclass (``ControllerParams``,
                       ``HysteresisParams`` or ``BoucWenParams``); infinities spelled
                       ``"inf"``/``"-inf"`` so they round-trip (``max_step: inf`` = no limit)
``controller_feedback`` JSON of the ``FeedbackParams``, only with joint feedback on
``controller_lag``     JSON {params: LagParams, gamma_delay}: a rival mode with preview_s auto
``period_s``           ``repr`` of the loop period, s
``initial_command``    ``hold``: the controller starts from the command held while enabling
``axes``               a log of several axes: JSON list of their names; the keys of
                       :data:`AXIS_KEYS` are then in each axis's ``bowdend/axis/<name>`` record

``params_from_metadata`` and ``controller_from_metadata`` rebuild the controller the
daemon ran from these alone (``replay --verify`` re-runs it bit for bit).
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from dataclasses import MISSING, asdict, fields
from enum import Enum
from typing import Any, Mapping

from bowdend import __version__
from bowdend.control import adaptive as ad
from bowdend.control import boucwen as bw
from bowdend.control import feedback as fbk
from bowdend.control import hysteresis as hy
from bowdend.control import modes
from bowdend.control.lag import LagParams
from bowdend.errors import UsageError
from bowdend.log.jsonsafe import jsonable
from bowdend.log.reader import TickTable
from bowdend.log.sink import METADATA_NAME

__all__ = ["KEYS", "AXIS_KEYS", "PARAMS_OF_MODE", "written", "metadata_of", "mode_of", "mode_label", "period_s",
           "logged_period", "period_from",
           "controller_json", "rebuild", "params_from_metadata", "controller_from_metadata"]

#: Every key :func:`written` may write (``controller_feedback`` only with feedback on).
KEYS = ("version", "config", "config_source", "controller_mode", "controller", "period_s",
        "initial_command", "controller_feedback", "controller_lag")
#: The keys of :func:`written` that are one axis's: a log of several axes has them in each axis's
#: ``bowdend/axis/<name>`` record and not in ``bowdend`` (issue #19); the rest are the run's.
AXIS_KEYS = ("controller_mode", "controller", "controller_feedback", "controller_lag", "initial_command")
#: The params dataclass each non-backlash mode logs in its ``controller`` metadata.
PARAMS_OF_MODE: dict[str, type] = {"hysteresis": hy.HysteresisParams, "bouc-wen": bw.BoucWenParams}


# ------------------------------------------------------------------------- written

def written(*, config_text: str, config_source: str, period_s: float, mode: str, params: Any,
            feedback: fbk.FeedbackParams | None = None, lag: Any = None, lag_gamma: float = 0.0) -> dict[str, str]:
    """The metadata of a run: ``params`` is the mode's resolved params dataclass (what
    ``replay --verify`` re-runs), ``feedback`` the joint-feedback gains (logged when active)."""
    meta = {"version": __version__, "config": config_text, "config_source": config_source,
            "controller_mode": mode, "controller": _json(params),
            "period_s": repr(period_s),
            # the controller starts from the command held while enabling (verify re-runs it so)
            "initial_command": "hold"}
    if feedback is not None and feedback.active:
        meta["controller_feedback"] = _json(feedback)
    if lag is not None:       # a rival mode with preview_s auto (modes.with_lag)
        meta["controller_lag"] = json.dumps({"params": jsonable(asdict(lag), "text"), "gamma_delay": lag_gamma})
    return meta


def _json(params: Any) -> str:
    return json.dumps(jsonable(asdict(params), "text"))


# ------------------------------------------------------------------------- read back

def metadata_of(table: TickTable) -> dict[str, str]:
    """The ``bowdend`` metadata of a log ({} if it has none)."""
    return dict(table.metadata.get(METADATA_NAME, {}))


def controller_json(meta: Mapping[str, str]) -> dict[str, Any]:
    """The decoded ``controller`` metadata; a UsageError when missing or not a JSON object."""
    text = meta.get("controller")
    if not text:
        raise UsageError("the log has no 'controller' metadata (written by a bowdend older than 0.1?): "
                         "cannot rebuild the controller")
    return _object(meta, "controller")


def _object(meta: Mapping[str, str], key: str) -> dict[str, Any]:
    """The JSON object of metadata ``key``; a UsageError when it is not one."""
    try:
        raw = json.loads(meta[key])
    except json.JSONDecodeError as exc:
        raise UsageError(f"the log's '{key}' metadata is not JSON: {exc}") from None
    if not isinstance(raw, dict):
        raise UsageError(f"the log's '{key}' metadata is not a JSON object")
    return raw


def mode_of(meta: Mapping[str, str]) -> str | None:
    """The log's controller mode: ``controller_mode`` metadata, else (older logs) the
    ``mode`` in the ``controller`` JSON; None if neither is readable."""
    mode = meta.get("controller_mode")
    if mode:
        return mode
    try:
        return json.loads(meta.get("controller") or "{}").get("mode")
    except (ValueError, AttributeError):
        return None


def mode_label(meta: Mapping[str, str]) -> str:
    """The mode as tables show it: ``adaptive``, ``hysteresis+fb`` (joint feedback on), ``?``."""
    return (mode_of(meta) or "?") + ("+fb" if meta.get("controller_feedback") else "")


def period_s(table: TickTable) -> float:
    """The loop period of a log: the ``period_s`` metadata, else from ``t_ns`` and ``tick``."""
    t, k = table["t_ns"], table["tick"]
    return period_from(metadata_of(table), (int(t[0]), int(t[-1]), int(k[0]), int(k[-1])) if len(t) > 1 else None)


def logged_period(meta: Mapping[str, str]) -> float | None:
    """The ``period_s`` metadata as a number (any number, as logged), None if missing or none."""
    try:
        return float(meta["period_s"])
    except (KeyError, ValueError):
        return None


def period_from(meta: Mapping[str, str], ends: tuple[int, int, int, int] | None) -> float:
    """:func:`period_s` from the metadata and ``ends`` = (first ``t_ns``, last ``t_ns``, first
    ``tick``, last ``tick``) of at least two ticks (None: fewer): for a reader that holds the ticks
    in parts (the Parquet export)."""
    p = logged_period(meta)
    if p is not None:
        return p
    if ends is not None and ends[3] > ends[2]:
        return float(ends[1] - ends[0]) / float(ends[3] - ends[2]) / 1e9
    return 1e-3


def _value(tp: Any, v: Any, where: str) -> Any:
    """A logged JSON value back into the field type ``tp`` of a params dataclass. Numbers
    are kept as logged (JSON keeps int vs float); infinities come back from "inf"/"-inf"."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):     # Optional[X]: None or an X
        if v is None:
            return None
        inner = [a for a in typing.get_args(tp) if a is not type(None)]
        return _value(inner[0], v, where) if len(inner) == 1 else v
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if not isinstance(v, dict):
            raise ValueError(f"{where}: expected an object, got {v!r}")
        return rebuild(tp, v, where)
    if isinstance(tp, type) and issubclass(tp, Enum):
        return tp(v)
    if tp is float:
        return float(v) if isinstance(v, str) else v
    if tp is int:
        return int(v)
    if tp is bool:
        if not isinstance(v, bool):
            raise ValueError(f"{where}: expected true/false, got {v!r}")
        return v
    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_value(args[0], x, where) for x in v)
        if len(args) != len(v):
            raise ValueError(f"{where}: expected {len(args)} values, got {v!r}")
        return tuple(float(x) if a is float else _value(a, x, where) for a, x in zip(args, v))
    return v


def rebuild(cls: type, raw: Mapping[str, Any], where: str = "controller") -> Any:
    """``cls(**raw)`` for the JSON of ``dataclasses.asdict(cls(...))`` (nested dataclasses,
    tuples, enums, spelled infinities). A field added later with a default takes it for
    older logs; a missing or unknown field is a UsageError (another bowdend's params)."""
    known = {f.name: f for f in fields(cls)}
    missing = {n for n, f in known.items()
               if n not in raw and f.default is MISSING and f.default_factory is MISSING}
    extra = set(raw) - set(known)
    if missing or extra:
        raise UsageError(f"the log's {where} parameters do not match this bowdend's {cls.__name__} "
                         f"(missing {sorted(missing)}, unknown {sorted(extra)})")
    hints = typing.get_type_hints(cls)
    try:
        return cls(**{name: _value(hints[name], value, f"{where}.{name}") for name, value in raw.items()})
    except (TypeError, ValueError) as exc:
        raise UsageError(f"the log's '{where}' metadata cannot be read: {exc}") from None


def params_from_metadata(meta: Mapping[str, str]) -> ad.ControllerParams:
    """The ``ControllerParams`` of a log of the backlash modes (none/fixed/direct/adaptive)
    without joint feedback: what the what-if runs re-simulate. ``controller_from_metadata``
    rebuilds every mode."""
    mode = mode_of(meta)
    if mode is not None and mode not in modes.ADAPTIVE_FAMILY:
        raise UsageError(f"this log ran controller.mode {mode}: what-if runs re-simulate only "
                         "none/fixed/direct/adaptive so far (--verify re-runs every mode)")
    if meta.get("controller_feedback"):
        raise UsageError("this log ran with controller.feedback: what-if runs do not simulate joint feedback yet "
                         "(--verify re-runs it)")
    raw = controller_json(meta)
    try:
        return rebuild(ad.ControllerParams, raw)
    except UsageError as exc:
        raise UsageError(f"{exc} (log version {meta.get('version', '?')})") from None


def controller_from_metadata(meta: Mapping[str, str]) -> modes.Controller:
    """The ``modes.Controller`` the daemon ran, rebuilt from the log's metadata alone."""
    mode = mode_of(meta)
    raw = controller_json(meta)
    version = f" (log version {meta.get('version', '?')})"
    try:
        if mode is None or mode in modes.ADAPTIVE_FAMILY:
            params = rebuild(ad.ControllerParams, raw)
            feedback = fbk.OFF
            if meta.get("controller_feedback"):
                feedback = rebuild(fbk.FeedbackParams, _object(meta, "controller_feedback"), "controller_feedback")
            return modes.adaptive_family(params, feedback)
        rival = None
        if mode == "hysteresis":
            rival = modes.hysteresis(rebuild(hy.HysteresisParams, raw))
        elif mode == "bouc-wen":
            rival = modes.bouc_wen(rebuild(bw.BoucWenParams, raw))
        if rival is not None:
            if not meta.get("controller_lag"):
                return rival
            lag = _object(meta, "controller_lag")
            gamma_delay = lag.get("gamma_delay", 0.0)
            if not isinstance(lag.get("params"), dict) or not isinstance(gamma_delay, (int, float)):
                raise UsageError("the log's 'controller_lag' metadata is not {params: {...}, gamma_delay: number}")
            return modes.with_lag(rival, rebuild(LagParams, lag["params"], "controller_lag"), float(gamma_delay))
    except UsageError as exc:
        raise UsageError(f"{exc}{version}") from None
    raise UsageError(f"this log ran controller.mode {mode!r}, which this bowdend does not know{version}")
