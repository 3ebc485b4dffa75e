"""A simulated LabDrive for bowdend's simulated rig (bowdend.drivers.base.SimMotorNode).

The rig calls ``handle`` with every frame on the bus, ``sample`` on each SYNC (the drive's status
goes out then) and ``command_rad`` for where the plant's motor is driven: the target while
enabled, else wherever the motor is (``hold``). ``inject_fault`` puts the drive in fault.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import can

from bowdend.drivers.base import SimTiming

from . import codec
from .adapter import LabDriveSettings


class SimLabDrive:
    def __init__(self, node_id: int, rad_per_turn: float, settings: LabDriveSettings | None,
                 timing: SimTiming) -> None:
        s = settings or LabDriveSettings()
        self.command_id = s.command_base + node_id
        self.status_id = s.status_base + node_id
        self.counts_per_rad = s.counts_per_turn / rad_per_turn
        self.rad_per_turn = rad_per_turn
        self.state = codec.DISABLED
        self.error = 0
        self.target: float | None = None     # joint-side rad
        self.commands = 0
        self.controls: list[int] = []         # each change of the control byte, in order

    def inject_fault(self, error: int = 1) -> None:
        self.state, self.error, self.target = codec.FAULT, error, None

    def boot_frames(self) -> list[can.Message]:
        return []

    def handle(self, msg: can.Message, motor_rad: float) -> list[can.Message]:
        if msg.arbitration_id != self.command_id or msg.is_extended_id or msg.is_remote_frame:
            return []
        c = codec.decode_command(msg)
        self.commands += 1
        if not self.controls or self.controls[-1] != c.control:
            self.controls.append(c.control)
        if c.control == codec.DISABLE and self.state != codec.FAULT:
            self.state, self.target = codec.DISABLED, None
        elif c.control == codec.ENABLE and self.state != codec.FAULT:
            self.state, self.target = codec.ENABLED, c.counts / self.counts_per_rad
        elif c.control == codec.CLEAR_FAULT and self.state == codec.FAULT:
            self.state, self.error = codec.DISABLED, 0
        return []           # the status goes out on SYNC

    def command_rad(self, hold: float) -> float:
        return self.target if self.state == codec.ENABLED and self.target is not None else hold

    def sample(self, t: float, motor_rad: float, motor_vel: float) -> list[can.Message]:
        return [codec.encode_status(self.status_id, round(motor_rad * self.counts_per_rad),
                                    motor_vel / self.rad_per_turn, self.state, self.error)]


if TYPE_CHECKING:   # never runs: `mypy bowdend_labdrive` checks the class against bowdend's contract
    from bowdend.drivers.base import SimMotorNode

    _contract: type[SimMotorNode] = SimLabDrive
