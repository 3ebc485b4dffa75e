"""The host side of a LabDrive: what bowdend's loop calls (bowdend.drivers.base.MotorDrive).

No I/O and no clock: the loop sends the frames these methods return and feeds every frame whose
id is in ``rx_ids`` to ``on_frame``. Positions are joint-side rad; ``rad_per_turn`` converts to
motor turns. The drive sends its status on each SYNC, so ``needs_sync`` is true and a tick with
nothing to command (``poll_frames``) sends nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import can

from bowdend.drivers.base import FramesAhead
from bowdend.drivers.errors import BowdendError, MalformedFrame

from . import codec


@dataclass(frozen=True)
class LabDriveSettings:
    """The protocol's own keys of the motor section (motor.counts_per_turn: ...). The metadata
    lo/hi/choices are checked by bowdend's config layer: an error names the file and the key."""
    counts_per_turn: int = field(default=10000, metadata={"lo": 1, "hi": 1 << 24})
    command_base: int = field(default=0x300, metadata={"lo": 0, "hi": 0x780})
    status_base: int = field(default=0x380, metadata={"lo": 0, "hi": 0x780})

    def __post_init__(self) -> None:
        if abs(self.command_base - self.status_base) < 0x80:
            raise BowdendError(f"labdrive: command_base {self.command_base:#x} and status_base "
                               f"{self.status_base:#x} must be 0x80 apart (a range of node ids each)")


class LabDrive(FramesAhead):
    """One LabDrive as the loop sees it."""

    SETTINGS = LabDriveSettings
    NODE_IDS = (1, 0x7F)        # checked at check-config against motor.node_id
    needs_sync = True           # the status comes on SYNC

    def __init__(self, node_id: int, rad_per_turn: float, settings: LabDriveSettings = LabDriveSettings(),
                 period_s: float = 1e-3) -> None:
        self.node_id = node_id
        self.s = settings
        self.command_id = settings.command_base + node_id
        self.rx_ids = frozenset((settings.status_base + node_id,))
        self.rad_per_count = rad_per_turn / settings.counts_per_turn    # joint rad per motor count
        self.rad_per_turn = rad_per_turn
        self.offset = 0.0
        self.position: float | None = None
        self.velocity = 0.0
        self.samples = 0
        self.state: int | None = None
        self._enable_at: int | None = None      # samples when enabling began
        self._disable_at: int | None = None     # samples when the disable went out
        self._fault: str | None = None

    # --- feedback ----------------------------------------------------------------------------

    def on_frame(self, msg: can.Message) -> None:
        st = codec.decode_status(msg)           # MalformedFrame on a wrong DLC or RTR: counted, skipped
        if st.state not in codec.STATES:
            raise MalformedFrame("labdrive.status", f"state {st.state}")
        self.position = st.counts * self.rad_per_count + self.offset
        self.velocity = st.velocity * self.rad_per_turn
        self.state = st.state
        self.samples += 1
        if st.state == codec.FAULT and self._fault is None:
            self._fault = f"labdrive node {self.node_id}: error {st.error} ({codec.ERRORS.get(st.error, 'unknown')})"

    def fault(self) -> str | None:
        return self._fault

    def state_text(self) -> str:
        return codec.STATES.get(self.state, "?") if self.state is not None else "?"

    def is_enabled(self) -> bool:
        return (self._enable_at is not None and self._disable_at is None and self.samples > self._enable_at
                and self.state == codec.ENABLED)

    def is_idle(self) -> bool:
        """Disabled: never enabled, or a status after the disable says it is no longer enabled."""
        if self._enable_at is None:
            return True
        return self._disable_at is not None and self.samples > self._disable_at and self.state != codec.ENABLED

    # --- commands ----------------------------------------------------------------------------

    def _counts(self, position: float) -> int | None:
        c = (position - self.offset) / self.rad_per_count
        return round(c) if math.isfinite(c) and codec.INT32[0] <= c <= codec.INT32[1] else None

    def _command(self, position: float, velocity: float) -> list[can.Message]:
        counts = self._counts(position)
        if counts is None:
            if self._fault is None:
                self._fault = f"labdrive node {self.node_id}: command {position!r} rad is outside the int32 counts"
            return []
        return [codec.encode_command(self.command_id, counts, velocity / self.rad_per_turn, codec.ENABLE)]

    def start_frames(self) -> list[can.Message]:
        return [codec.encode_command(self.command_id, 0, 0.0, codec.DISABLE)]     # a known state: disabled

    def poll_frames(self) -> list[can.Message]:
        return []

    def enable_frames(self, position: float) -> list[can.Message]:
        self._enable_at = self.samples
        return self._command(position, 0.0)

    def command_frames(self, position: float, velocity: float = 0.0) -> list[can.Message]:
        return [] if self._disable_at is not None else self._command(position, velocity)

    def prepare_command(self, position: float, velocity: float = 0.0) -> list[can.Message] | None:
        """command_frames built ahead; None where it would set a fault."""
        if self._disable_at is not None or self._counts(position) is None:
            return None
        return self._command(position, velocity)

    def disable_frames(self) -> list[can.Message]:
        if self._disable_at is None:
            self._disable_at = self.samples
        return [codec.encode_command(self.command_id, 0, 0.0, codec.DISABLE)]

    def bus_frames_per_tick(self) -> tuple[int, ...]:
        return (8, 8)       # the command out, the status back


if TYPE_CHECKING:   # never runs: `mypy bowdend_labdrive` checks the class against bowdend's contract
    from bowdend.drivers.base import MotorDrive

    _contract: type[MotorDrive] = LabDrive
