"""What the loop expects of a drive or encoder adapter, and of a simulated node.

Adapters hold the latest decoded state (so they are stateful) but do no I/O:
the loop sends what ``*_frames`` return and feeds every received frame whose id
is in ``rx_ids`` to ``on_frame`` (an extended 29-bit id appears there as
``id | EXTENDED``). Positions are joint-side radians. A protocol
with its own settings declares them as a frozen dataclass ``SETTINGS`` on the
adapter class; the config layer validates the protocol's extra keys against it
and passes the instance as ``settings``.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any, Protocol

import can

# Route keys: an extended (29-bit) id is kept apart from the 11-bit id of the same number by
# this bit, as SocketCAN's CAN_EFF_FLAG does.
EXTENDED = 1 << 31


class Frame(can.Message):
    """The frames the driver layer builds: a ``can.Message`` whose deep copy is one
    constructor call. python-can's virtual bus deep-copies every frame it delivers, and
    ``Message.__deepcopy__`` (python-can 4.6) sends the data bytearray through ``copy``'s
    generic reduce path: 4.8-6.2 µs a frame on our VM, 3.7 of them the bytearray; this copy
    costs about a third of that, 1.8-2.2 µs (``python -m tests.bench.bench_floor`` prints both).
    Anything that takes a ``can.Message`` takes it."""

    __slots__ = ()

    def __deepcopy__(self, memo: dict[int, Any] | None) -> Frame:
        ch = self.channel
        return Frame(timestamp=self.timestamp, arbitration_id=self.arbitration_id,
                     is_extended_id=self.is_extended_id, is_remote_frame=self.is_remote_frame,
                     is_error_frame=self.is_error_frame,
                     channel=ch if ch is None or isinstance(ch, (str, int)) else copy.deepcopy(ch, memo),
                     dlc=self.dlc, data=bytearray(self.data), is_fd=self.is_fd, is_rx=self.is_rx,
                     bitrate_switch=self.bitrate_switch, error_state_indicator=self.error_state_indicator)


def route_key_of(msg: can.Message) -> int:
    return msg.arbitration_id | EXTENDED if msg.is_extended_id else msg.arbitration_id


@dataclass(frozen=True)
class NoSettings:
    pass


class MotorDrive(Protocol):
    """Built as cls(node_id, rad_per_turn, settings, period_s=loop period). The loop
    calls exactly one of poll_frames / command_frames per tick, so an adapter may
    count ticks there (heartbeat consumer timeouts, SDO retries)."""

    rx_ids: frozenset[int]
    needs_sync: bool
    position: float | None
    samples: int

    def on_frame(self, msg: can.Message) -> None: ...
    def fault(self) -> str | None: ...
    def align(self, joint_position: float) -> None: ...
    def start_frames(self) -> list[can.Message]: ...
    def enable_frames(self, position: float) -> list[can.Message]: ...
    def is_enabled(self) -> bool: ...
    def command_frames(self, position: float, velocity: float = 0.0) -> list[can.Message]: ...
    def poll_frames(self) -> list[can.Message]: ...
    def disable_frames(self) -> list[can.Message]: ...
    def is_idle(self) -> bool: ...
    def bus_frames_per_tick(self) -> tuple[int, ...]:
        """DLCs of the frames this device puts on the bus per tick, both directions
        (for the bus-load check at start-up)."""
        ...

    # Optional, for loop.prepare (the frames built in the spin before the deadline):
    #   prepare_command(position, velocity=0.0) -> token | None
    #       builds what command_frames(position) would return without changing the adapter;
    #       None when it cannot (the loop then calls command_frames at the deadline);
    #   prepared_frames(token) -> list[can.Message]
    #       at the deadline, instead of command_frames: the tick's bookkeeping, and the
    #       same frames and state command_frames(position) would have given.
    # A token is only used if no frame reached on_frame since it was built.


class JointEncoder(Protocol):
    """Built as cls(node_id, counts_per_rev, sign, offset_rad, settings, period_s=...).
    poll_frames is called once per tick in every phase."""

    rx_ids: frozenset[int]
    needs_sync: bool
    position: float | None
    samples: int

    def on_frame(self, msg: can.Message) -> None: ...
    def fault(self) -> str | None: ...
    def start_frames(self) -> list[can.Message]: ...
    def poll_frames(self) -> list[can.Message]: ...
    def bus_frames_per_tick(self) -> tuple[int, ...]: ...


@dataclass(frozen=True)
class SimTiming:
    """What every simulated node may need besides its protocol settings."""
    motor_counts_per_turn: int
    encoder_period_s: float
    heartbeat_period_s: float


class SimMotorNode(Protocol):
    """Built as cls(node_id, rad_per_turn, settings, timing)."""

    def handle(self, msg: can.Message, motor_rad: float) -> list[can.Message]: ...
    def command_rad(self, hold: float) -> float: ...
    def sample(self, t: float, motor_rad: float, motor_vel: float) -> list[can.Message]: ...
    def boot_frames(self) -> list[can.Message]: ...


class SimJointNode(Protocol):
    """Built as cls(node_id, counts_per_rev, sign, settings, timing)."""

    def handle(self, msg: can.Message) -> list[can.Message]: ...
    def sample(self, t: float, joint_rad: float) -> list[can.Message]: ...
    def boot_frames(self) -> list[can.Message]: ...


def settings_of(cls: Any) -> type:
    return getattr(cls, "SETTINGS", NoSettings)
