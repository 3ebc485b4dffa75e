"""Changes to a running loop (`bowdend set`): validated where they come in, applied at a
tick boundary by the loop thread.

Why a whitelist: a key the loop reads once at start (the rate, the bus, the drives) cannot
change under it, and a key of the safety section must not change without a restart. The
keys here are the ones an experiment tunes while the joint moves: the reference and the
feedback gains, γ, the rate limit. Everything else is refused with exit 2, nothing changed.

Validation (the whole config re-checked, a file reference loaded, a stream's socket bound)
runs in the caller's thread, so the loop only swaps finished objects.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any, NamedTuple

from bowdend import config as config_mod
from bowdend.config import Config
from bowdend.errors import ConfigError

SETTABLE = frozenset({
    "reference.kind", "reference.amplitude", "reference.frequency", "reference.offset", "reference.phase",
    "reference.path", "controller.feedback.kp", "controller.feedback.ki", "controller.feedback.kd",
    "controller.gamma", "controller.rate_limit",
})
MAX_CHANGES = 16
SOURCE = "bowdend set"
_CANCEL = threading.Lock()        # a cancel and the loop's apply never both win


class Change(NamedTuple):
    key: str
    old: Any
    new: Any


def value_of(cfg: Config, key: str) -> Any:
    node: Any = cfg
    for part in key.split("."):
        node = getattr(node, part)
    return list(node) if isinstance(node, tuple) else node


@dataclass
class Prepared:
    """A validated set of changes, with what the loop swaps in."""
    cfg: Config
    changes: tuple[Change, ...]
    controller: Any = None          # a new modes.Controller when a controller key changed
    trajectory: Any = None          # the loaded file when the reference is a file
    receiver: Any = None            # an open SetpointReceiver when the reference becomes a stream
    reference_changed: bool = False
    base: Any = None                # the config it was checked against


@dataclass
class Batch:
    """The changes of one submission to a config of several axes: one Prepared per axis it
    touches (``axis.NAME.KEY``, or a controller key meaning every axis), applied at one tick
    boundary, all or none."""
    parts: tuple[tuple[int, str, Prepared], ...]     # (axis index, axis name, its prepared change)

    @property
    def changes(self) -> tuple[Change, ...]:
        """What the caller is told: each key as it addresses one axis (axis.NAME.KEY)."""
        return tuple(Change(f"axis.{name}.{c.key}", c.old, c.new) for _, name, p in self.parts for c in p.changes)


def parts_of(prepared: Prepared | Batch) -> tuple[tuple[int, str | None, Prepared], ...]:
    """(axis index, name or None for the one axis of a one-axis config, Prepared) of a submission."""
    return prepared.parts if isinstance(prepared, Batch) else ((0, None, prepared),)


@dataclass
class Pending:
    """A submitted change as the caller waits for it."""
    prepared: Prepared | Batch
    applied_tick: int | None = None
    error: str | None = None
    _done: threading.Event = field(default_factory=threading.Event)

    @property
    def changes(self) -> tuple[Change, ...]:
        return self.prepared.changes

    def wait(self, timeout_s: float) -> int | None:
        """The tick the change took effect at (None: not within timeout_s, or refused: see error)."""
        self._done.wait(timeout_s)
        return self.applied_tick

    claimed: bool = False           # the loop has taken it (a cancel is too late)

    def claim(self) -> bool:
        """The loop takes it (False: it was cancelled first and must not apply)."""
        with _CANCEL:
            if self._done.is_set():
                return False
            self.claimed = True
            return True

    def cancel(self) -> bool:
        """Take the change back if the loop has not taken it yet (True: it never will apply)."""
        with _CANCEL:
            if self._done.is_set() or self.claimed:
                return False
            self.done(None, "cancelled before it took effect")
            return True

    def done(self, tick: int | None, error: str | None = None) -> None:
        self.applied_tick, self.error = tick, error
        self._done.set()


def _checked(a: Any) -> str:
    """The key of one ``KEY=VALUE`` assignment (ConfigError for a malformed one)."""
    if not isinstance(a, str):
        raise ConfigError(SOURCE, "", "each change must be a string KEY=VALUE")
    key, sep, _ = a.partition("=")
    if not sep:
        raise ConfigError(SOURCE, key[:60], "must look like section.key=value")
    return key


def _not_settable(key: str, shown: str) -> None:
    if key not in SETTABLE:
        raise ConfigError(SOURCE, shown[:60], "cannot change while running (restart with --set); keys that "
                          f"can: {', '.join(sorted(SETTABLE))}")


def route(assignments: list[str], names: list[str], multi: bool) -> dict[int, list[str]]:
    """Which axis each ``KEY=VALUE`` changes: {axis index: [section.key=value, ...]} in the
    order given. ``axis.NAME.section.key`` is that axis (also ``axis.axis0.…`` of a one-axis
    config); with several axes a plain key of an inherited section (controller) is every
    axis, and one of a section each axis has its own (reference) is refused, naming the axes:
    which cable a reference change means must be said, never guessed."""
    if not isinstance(assignments, list) or not assignments:
        raise ConfigError(SOURCE, "", "nothing to set: give KEY=VALUE")
    if len(assignments) > MAX_CHANGES:
        raise ConfigError(SOURCE, "", f"at most {MAX_CHANGES} changes at once")
    from bowdend.config_axes import INHERITED
    out: dict[int, list[str]] = {}
    for a in assignments:
        key = _checked(a)
        if key.startswith("axis."):
            _, name, inner = (key.split(".", 2) + ["", ""])[:3]
            if name not in names or not inner:
                raise ConfigError(SOURCE, key[:60], f"expected axis.NAME.SECTION.KEY=VALUE with NAME one of "
                                  f"{', '.join(names)}")
            _not_settable(inner, key)
            out.setdefault(names.index(name), []).append(inner + a[len(key):])
            continue
        _not_settable(key, key)
        if not multi:
            out.setdefault(0, []).append(a)
        elif key.split(".")[0] in INHERITED:
            for i in range(len(names)):
                out.setdefault(i, []).append(a)
        else:
            raise ConfigError(SOURCE, key[:60], f"each axis has its own {key.split('.')[0]}: say axis.NAME.{key} "
                              f"(NAME one of {', '.join(names)})")
    return dict(sorted(out.items()))


def prepare(cfg: Config, assignments: list[str], *, peak_velocity: Any = None, open_receiver: Any = None) -> Prepared:
    """Validate ``KEY=VALUE`` assignments against the running config ``cfg``.

    ConfigError (exit 2, nothing changed) for a key that cannot change while running, a bad
    value, or a file that does not load. ``open_receiver(cfg)``: opens the stream's socket when
    the reference becomes a stream (the daemon passes it; bind errors are ConfigErrors too).
    """
    if not isinstance(assignments, list) or not assignments:
        raise ConfigError(SOURCE, "", "nothing to set: give KEY=VALUE")
    if len(assignments) > MAX_CHANGES:
        raise ConfigError(SOURCE, "", f"at most {MAX_CHANGES} changes at once")
    for a in assignments:
        key = _checked(a)
        _not_settable(key, key)
    new = config_mod.override(cfg, assignments)
    keys = sorted({a.partition("=")[0] for a in assignments})
    changes = tuple(Change(k, value_of(cfg, k), value_of(new, k)) for k in keys
                    if value_of(cfg, k) != value_of(new, k))
    prepared = Prepared(new, changes, base=cfg)
    if not changes:
        return prepared
    from bowdend.runtime import build
    ref_keys = [c.key for c in changes if c.key.startswith("reference.")]
    prepared.reference_changed = bool(ref_keys)
    if new.reference.kind == "file" and ref_keys:
        from bowdend.runtime import trajfile
        prepared.trajectory = trajfile.load(new)
    if any(c.key.startswith("controller.") for c in changes):
        peak = peak_velocity(new, prepared.trajectory) if peak_velocity is not None else None
        prepared.controller = build.controller(new, peak_velocity=peak)
    if new.reference.kind == "stream" and cfg.reference.kind != "stream" and open_receiver is not None:
        prepared.receiver = open_receiver(new)
    return prepared
