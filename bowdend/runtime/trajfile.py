"""reference.kind file: the trajectory read from disk (a CSV or an MCAP log) and checked
against the rig's limits before any CAN traffic.

Every failure is a ConfigError on ``reference.path`` naming the file and the line (CSV), the
tick (a bowdend log) or the message (another MCAP channel): exit 2 (docs/reference.md).
"""

from __future__ import annotations

import json
import math
import re
import warnings
from pathlib import Path
from typing import Any

import numpy as np
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader

from bowdend.config import EMBEDDED, Config
from bowdend.control.trajectory import MAX_ROWS, Trajectory, TrajectoryError, fmt, parse_csv_lines
from bowdend.errors import ConfigError
from bowdend.log import schema
from bowdend.log.mcaprecords import MAGIC
from bowdend.log.reader import read_ticks

AXIS_TICK = re.compile(r"/bowdend/[A-Za-z][A-Za-z0-9_-]{0,31}/tick")   # an axis's ticks in a log of several

__all__ = ["load", "check_at_start", "resolve"]

MAX_CSV_BYTES = 256 << 20           # ~4 M rows: MAX_ROWS
# /bowdend/tick fields that are positions, and the logged velocity that goes with each
_TICK_FIELDS = {"joint_position": None, "reference": "reference_velocity", "target": "target_velocity",
                "command": None, "motor_position": None}


class _Bad(Exception):
    """A failure already worded (without the file's name)."""


def resolve(cfg: Config) -> Path:
    """reference.path: relative paths in a config file are relative to the file's directory
    (``--set`` made them absolute already)."""
    p = Path(cfg.reference.path or "")
    if not p.is_absolute() and cfg.source != EMBEDDED:
        p = Path(cfg.source).parent / p
    return p


def load(cfg: Config) -> Trajectory:
    """The trajectory of ``cfg.reference`` (time_scale and repeat applied), validated against
    the velocity limit and safety.joint_limits. Raises ConfigError (exit 2)."""
    r = cfg.reference
    path = resolve(cfg)

    def fail(text: str) -> ConfigError:
        return ConfigError(cfg.source, "reference.path", f"{path}{text if text.startswith(' ') else ': ' + text}")

    try:
        t, p, v, lines, unit = _read(path, r.topic, r.field)
        scale = r.time_scale
        tt = [x * scale for x in t]
        vv = None if v is None else [x / scale for x in v]
        traj = Trajectory.from_samples(tt, p, vv, repeat=r.repeat, lines=lines, unit=unit)
    except _Bad as exc:
        raise fail(str(exc)) from None
    except TrajectoryError as exc:
        raise fail(_where(exc)) from None
    vmax = r.max_velocity if r.max_velocity is not None else cfg.controller.rate_limit
    key = "reference.max_velocity" if r.max_velocity is not None else "controller.rate_limit"
    try:
        traj.check(None, None, vmax)
    except TrajectoryError as exc:
        raise fail(f"{_where(exc)} ({key}; a larger reference.time_scale plays the file slower)") from None
    limits = cfg.safety.joint_limits
    if limits is not None:
        lo, hi = limits
        if r.offset is not None:
            try:
                traj.check(lo, hi, math.inf, r.offset)
            except TrajectoryError as exc:
                raise fail(f"{_where(exc)} (reference.offset {r.offset:g} + the file's position; "
                           f"safety.joint_limits [{lo:g}, {hi:g}])") from None
        else:
            (mn, at_mn), (mx, at_mx) = traj.locate("min"), traj.locate("max")
            if mx - mn > hi - lo:
                where = "" if at_mn is None else f" ({unit} {at_mn}: {fmt(mn)} rad, {unit} {at_mx}: {fmt(mx)} rad)"
                raise fail(f"the positions span {fmt(mx - mn)} rad{where}, more than safety.joint_limits "
                           f"[{lo:g}, {hi:g}] allows ({hi - lo:g} rad) wherever the joint starts")
    return traj


def check_at_start(traj: Trajectory, offset: float, cfg: Config) -> str | None:
    """With the offset known (the joint's position at start, or reference.offset): the fault
    text if offset + θ leaves safety.joint_limits anywhere, else None."""
    limits = cfg.safety.joint_limits
    if limits is None:
        return None
    lo, hi = limits
    try:
        traj.check(lo, hi, math.inf, offset)
    except TrajectoryError as exc:
        return (f"reference file {resolve(cfg)} {_where(exc).lstrip()}: with the offset {fmt(offset)} rad "
                f"the trajectory leaves safety.joint_limits [{lo:g}, {hi:g}]")
    return None


def _where(exc: TrajectoryError) -> str:
    return f" {exc}" if exc.line is not None else exc.reason


def _read(path: Path, topic: str, field: str) -> tuple[list[float], list[float], list[float] | None, list[int], str]:
    """(t s, position rad, velocity or None, source position of each sample, its unit)."""
    try:
        if not path.is_file():
            raise _Bad("no such file" if not path.exists() else "not a regular file")
        with open(path, "rb") as f:
            head = f.read(len(MAGIC))
            if head == MAGIC:
                f.close()
                return _read_mcap(path, topic, field)
            data = head + f.read(MAX_CSV_BYTES + 1 - len(head))
    except OSError as exc:
        raise _Bad(f"cannot read: {exc.strerror or exc}") from None
    if len(data) > MAX_CSV_BYTES:
        raise _Bad(f"larger than {MAX_CSV_BYTES >> 20} MiB: not a trajectory CSV")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        raise _Bad(f" line {line}: not UTF-8 text (byte 0x{data[exc.start]:02x}); a CSV t,position[,velocity] "
                   "or an MCAP log is expected") from None
    if "\x00" in text:
        line = text[:text.index("\x00")].count("\n") + 1
        raise _Bad(f" line {line}: a NUL byte: not a text CSV (t,position[,velocity]) nor an MCAP log")
    t, p, v, lines = parse_csv_lines(text)
    return t, p, v, lines, "line"


def _read_mcap(path: Path, topic: str, field: str) -> tuple[list[float], list[float], list[float] | None,
                                                             list[int], str]:
    if topic == schema.TOPIC or AXIS_TICK.fullmatch(topic):     # a one-axis log's ticks, or one axis's
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")         # a cut log: the ticks recovered are the trajectory
            try:
                table = read_ticks(path, validate_crc=True, threads=0, topic=topic)
            except (ValueError, OSError) as exc:
                raise _Bad(f"not a readable MCAP log ({str(exc).removeprefix(f'{path}: ')})") from None
        if table.has_tick_channel:
            return _from_ticks(table, field, topic)
        cut = " (the file is cut or damaged)" if table.truncated or table.damage else ""
        raise _Bad(f"no channel {topic}{_found(table.topics)}{cut}")
    return _from_json(path, topic, field)


def _found(topics: dict[str, str]) -> str:
    listed = ", ".join(f"{t} ({s or 'no schema'})" for t, s in sorted(topics.items()))
    return f"; its channels: {listed}" if listed else "; it has no channels"


def _from_ticks(table: Any, field: str, topic: str = schema.TOPIC
                ) -> tuple[list[float], list[float], list[float] | None, list[int], str]:
    if field not in _TICK_FIELDS:
        raise _Bad(f"reference.field {field!r} is not a position of {topic}: one of "
                   f"{', '.join(_TICK_FIELDS)}")
    pos = np.asarray(table[field], dtype=float)
    vel_name = _TICK_FIELDS[field]
    vel = None if vel_name is None else np.asarray(table[vel_name], dtype=float)
    keep = (np.asarray(table["phase"]) == schema.Phase.RUNNING) & np.isfinite(pos)
    if vel is not None:
        keep &= np.isfinite(vel)
    n = int(keep.sum())
    if n < 2:
        raise _Bad(f"{n} tick{'' if n == 1 else 's'} of {topic} in the RUNNING phase with a finite {field}"
                   f" (of {len(pos)}): at least 2 needed")
    if n > MAX_ROWS:
        raise _Bad(f"{n} RUNNING ticks: more than {MAX_ROWS}")
    t_ns = np.asarray(table["t_ns"], dtype=np.int64)[keep]
    t = ((t_ns - t_ns[0]) * 1e-9).tolist()          # the ticks' deadlines: monotonic, exact spacing
    ticks = np.asarray(table["tick"])[keep].astype(np.int64).tolist()
    return t, pos[keep].tolist(), None if vel is None else vel[keep].tolist(), ticks, "tick"


def _from_json(path: Path, topic: str, field: str) -> tuple[list[float], list[float], None, list[int], str]:
    """A JSON-encoded channel: ``field`` a dotted path (``a.b.0``) to a number in each message;
    time: each message's log time."""
    schemas: dict[int, str] = {}
    topics: dict[str, str] = {}
    wanted: dict[int, str] = {}
    rows: list[tuple[int, int, bytes]] = []         # (log_time, message number, data)
    damaged = ""
    count = 0
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, skip_magic=False, emit_chunks=False).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec.name
                elif isinstance(rec, Channel):
                    topics[rec.topic] = schemas.get(rec.schema_id, "")
                    if rec.topic == topic:
                        wanted[rec.id] = rec.message_encoding
                elif isinstance(rec, Message) and rec.channel_id in wanted:
                    count += 1
                    if wanted[rec.channel_id] == "json":
                        if len(rows) >= MAX_ROWS:
                            raise _Bad(f"more than {MAX_ROWS} messages on {topic}")
                        rows.append((rec.log_time, count, rec.data))
        except _Bad:
            raise
        except Exception as exc:  # noqa: BLE001 - junk after the magic: mcap, struct, zstd and lz4 raise their own
            damaged = f" (cut or damaged after {count} messages of {topic}: {_short(str(exc) or type(exc).__name__)})"
    if not wanted:
        raise _Bad(f"no channel {topic}{_found(topics)}{damaged}")
    encodings = set(wanted.values())
    if "json" not in encodings:
        raise _Bad(f"channel {topic} is {'/'.join(sorted(encodings))}-encoded: only JSON channels (and bowdend's "
                   f"{schema.TOPIC}) can be read{damaged}")
    rows.sort(key=lambda r: r[0])
    t: list[float] = []
    p: list[float] = []
    lines: list[int] = []
    parts = field.split(".")
    for log_time, number, data in rows:
        p.append(_field(data, parts, field, number))
        t.append((log_time - rows[0][0]) * 1e-9)
        lines.append(number)
    if len(t) < 2:
        raise _Bad(f"{len(t)} JSON message{'' if len(t) == 1 else 's'} on {topic}: at least 2 needed{damaged}")
    return t, p, None, lines, "message"


def _field(data: bytes, parts: list[str], field: str, number: int) -> float:
    try:
        node: Any = json.loads(data)
    except (ValueError, RecursionError) as exc:
        raise _Bad(f" message {number}: not JSON ({_short(str(exc))})") from None
    for i, part in enumerate(parts):
        if isinstance(node, dict) and part in node:
            node = node[part]
        elif isinstance(node, list) and part.isdigit() and int(part) < len(node):
            node = node[int(part)]
        else:
            have = f" (its keys: {_short(', '.join(map(str, node)))})" if isinstance(node, dict) else ""
            raise _Bad(f" message {number}: no field {'.'.join(parts[:i + 1])!r}{have}")
    if isinstance(node, bool) or not isinstance(node, (int, float)):
        raise _Bad(f" message {number}: {field} is {_short(json.dumps(node))}, not a number")
    try:
        x = float(node)
    except OverflowError:
        x = math.inf
    if not math.isfinite(x):
        raise _Bad(f" message {number}: {field} is not finite")
    return x


def _short(s: str, n: int = 60) -> str:
    return s if len(s) <= n else s[:n] + "..."

