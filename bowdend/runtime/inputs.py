"""What comes into a running loop besides the CAN frames: setpoints from other programs
(reference.kind stream: each axis's UDP socket, and the live view's Foxglove clients) and
changes made at run time (`bowdend set`). The daemon takes both at the top of each tick.

Why per axis: each cable of a config with several axes has its own reference, so a stream
axis has its own socket (its own port) feeding its own ``pending``, and a change names the
axis it is for (``axis.NAME.KEY``; bowdend.runtime.changes.route). A submission touching
several axes is applied at one tick boundary, all of it or none.
"""

from __future__ import annotations

import collections
import threading
from typing import Any

from bowdend.config import Config
from bowdend.errors import ConfigError
from bowdend.log import schema
from bowdend.runtime import changes
from bowdend.runtime.refsource import open_receiver
from bowdend.runtime.result import controller_detail

MAX_SETPOINTS = 64             # setpoints taken per tick and axis (a flood waits in the socket buffer)
MAX_WAITING = 8                # changes submitted and not yet applied


class Inputs:
    def __init__(self, cfg: Config, axes: list[Any], sinks: list[Any], log: Any) -> None:
        self.axes, self.axis, self.log = axes, axes[0], log
        self.multi = bool(cfg.multi)
        self.names = [a.name for a in cfg.axes]
        self.receivers: list[Any] = []
        try:
            for a in cfg.axes:
                self.receivers.append(open_receiver(a.cfg) if a.cfg.reference.kind == "stream" else None)
        except BaseException:
            self.close()
            raise
        self.setpoint_sinks = [s for s in sinks if getattr(s, "accept_setpoints", False)]
        self._taking = self._any_input()     # whether a tick has setpoints to look for at all
        self.before_running = [0] * len(axes)   # setpoints that came while not RUNNING (not played)
        self._spun = -1                  # the tick whose setpoints the spin took
        self.changes: collections.deque[changes.Pending] = collections.deque()
        self._lock = threading.Lock()
        self._submitted = [ax.live_cfg for ax in axes]   # each axis's config with every submitted change
        self.events: list[dict] = []     # the changes applied, for status and the summary

    def _any_input(self) -> bool:
        return bool(self.setpoint_sinks) or any(rx is not None for rx in self.receivers)

    @property
    def receiver(self) -> Any:
        """The first axis's socket (the only one of a one-axis config)."""
        return self.receivers[0]

    # --- other threads ----------------------------------------------------------------------
    def submit(self, assignments: list[str], stopping: bool) -> changes.Pending:
        """Validate ``KEY=VALUE`` changes now (ConfigError: nothing changed) and queue them for
        the next tick boundary. Changes chain: each is checked against the ones before it."""
        with self._lock:
            if stopping:
                raise ConfigError(changes.SOURCE, "", "the loop is stopping: nothing changed")
            if len(self.changes) >= MAX_WAITING:
                raise ConfigError(changes.SOURCE, "", f"{MAX_WAITING} changes are waiting for the loop already")
            routed = changes.route(assignments, self.names, self.multi)
            parts: list[tuple[int, str, changes.Prepared]] = []
            try:
                for i, keys in routed.items():
                    ax = self.axes[i]
                    # on the config with every change still waiting (or, none waiting, the one
                    # applied: a change taken back is not built upon)
                    base = self._submitted[i] if self.changes else ax.live_cfg
                    prepared = changes.prepare(base, keys, peak_velocity=lambda c, t, ax=ax: ax.peak_velocity,
                                               open_receiver=open_receiver)
                    parts.append((i, self.names[i], prepared))
            except BaseException:
                for _, _, p in parts:          # refused whole: no socket of an earlier axis stays bound
                    if p.receiver is not None:
                        p.receiver.close()
                raise
            whole: changes.Prepared | changes.Batch = changes.Batch(tuple(parts)) if self.multi else parts[0][2]
            pending = changes.Pending(whole)
            for i, _, p in parts:
                self._submitted[i] = p.cfg
            self.changes.append(pending)
            return pending

    # --- the loop thread --------------------------------------------------------------------
    def take_setpoints(self, running: bool, tick: int, spin: bool = False) -> None:
        """This tick's setpoints, at most MAX_SETPOINTS per tick and axis (a flood waits in the
        socket's buffer, where the kernel drops what overflows). Taken in the spin before the
        deadline (``spin``), where the controller step is run ahead with them; the deadline
        then takes none (a setpoint that came in the last microseconds is the next tick's),
        so the step run ahead stands and the deadline only sends. A tick whose spin did not
        run (a late wake) leaves them to the next tick's spin too, unless the last one did
        not run either: a setpoint waits one tick at most, and the deadline decodes only
        when no spin does."""
        if not self._taking:
            return                          # no stream: nothing to take, every tick
        sinks = self.setpoint_sinks
        if spin:
            self._spun = tick
        elif self._spun >= tick - 1:
            return
        for i, ax in enumerate(self.axes):
            rx = self.receivers[i]
            room = MAX_SETPOINTS - len(ax.pending)
            got: list[tuple[Any, int]] = []
            if rx is not None and room > 0:
                got += [(sp, 0) for sp in rx.drain(room)]
            for sink in sinks:
                if room - len(got) > 0:
                    n = room - len(got)
                    got += [(sp, 1) for sp in (sink.poll_setpoints(n, axis=i) if self.multi
                                               else sink.poll_setpoints(n))]
            if not got:
                continue
            if not running:
                self.before_running[i] += len(got)    # nothing to play them into yet
                continue
            ax.pending += got

    def _why_not(self, pending: changes.Pending, stopping: bool) -> tuple[str | None, bool]:
        """(why the change is not applied now or None, whether it was cancelled)."""
        if not pending.claim():                      # a cancel from here on is too late
            return "taken back", True
        if stopping:
            return "the loop stopped before the change took effect", False
        parts = changes.parts_of(pending.prepared)
        if any(p.base is not self.axes[i].live_cfg for i, _, p in parts):
            return "an earlier change it was checked against was taken back: nothing changed, set it again", False
        for i, name, p in parts:
            why = self.axes[i].refusal(p)
            if why:
                return (f"axis {name}: {why}" if self.multi else why), False
        return None, False

    def apply_changes(self, tick: int, t_ns: int, t_s: float, stopping: bool, writer: Any) -> None:
        """The changes submitted since the last tick, at this tick's boundary, each logged
        (with several axes, the event's detail names the axis)."""
        while self.changes:
            pending = self.changes.popleft()
            parts = changes.parts_of(pending.prepared)
            why, cancelled = self._why_not(pending, stopping)
            if why is not None:
                for _, _, p in parts:
                    if p.receiver is not None:
                        p.receiver.close()
                if not cancelled:
                    pending.done(None, why)
                continue
            for i, name, prepared in parts:
                ax = self.axes[i]
                ax.apply(prepared, t_s)
                if prepared.reference_changed:
                    kind, rx = prepared.cfg.reference.kind, self.receivers[i]
                    if kind == "stream" and prepared.receiver is not None:
                        self.receivers[i] = prepared.receiver
                    elif kind != "stream" and rx is not None:
                        rx.close()
                        self.receivers[i] = None
                    self._taking = self._any_input()
                detail = controller_detail(ax.controller) if prepared.controller is not None else None
                if name is not None:
                    detail = {"axis": name, **(detail or {})}
                where = {"axis": name} if name is not None else {}
                for c in prepared.changes:
                    if writer is not None:
                        writer.write(schema.EventRecord(tick, t_ns, c.key, c.old, c.new, detail))
                    self.events.append({"tick": tick, **where, "key": c.key, "old": c.old, "new": c.new})
                    self.log.info("changed", key=c.key, old=c.old, new=c.new, tick=tick, **where)
            pending.done(tick)

    def counts(self, i: int = 0) -> dict[str, Any]:
        """Axis ``i``'s stream counters (status, summary): what came, what was made of it."""
        out: dict[str, Any] = {}
        rx = self.receivers[i]
        if rx is not None:
            out.update(received=rx.received, malformed=rx.malformed, refused=rx.refused, port=rx.port)
            if rx.last_malformed:
                out["last_malformed"] = rx.last_malformed
        for sink in self.setpoint_sinks:
            bad = sink.malformed_for(i) if self.multi else sink.setpoints_malformed
            out["foxglove_malformed"] = out.get("foxglove_malformed", 0) + bad
        src = self.axes[i].source
        if src is not None and hasattr(src, "counts"):
            out.update(src.counts())
        if self.before_running[i]:
            out["before_running"] = self.before_running[i]
        return out

    def close(self) -> None:
        for rx in self.receivers:
            if rx is not None:
                rx.close()
        while getattr(self, "changes", None):
            self.changes.popleft().done(None, "the loop ended before the change took effect")
