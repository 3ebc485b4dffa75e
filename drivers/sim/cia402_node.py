"""A simulated CiA 402 drive in Cyclic Synchronous Position, on raw frames.

It implements what the host adapter relies on, from the drive's side and with
the drive's own checks: NMT (boot-up, pre-operational, operational), an SDO
server for expedited transfers over a small object dictionary (sizes, access,
PDO-mapping rules of CiA 301 enforced with the standard abort codes), PDOs
built from whatever mapping was written, the power state machine stepped by
the controlword latched at each SYNC, EMCY on faults, a heartbeat producer
(0x1017, on sim time), RPDO deadline monitoring (0x1400:05) and a following
error check. ``inject_fault`` lets tests trip it.

Time is the rig's: ``sample`` runs on each SYNC, latches the last RPDO (the
PDOs are synchronous), steps the state machine and sends the TPDO.

A host that is gone sends no SYNC: while the rig serves, ``watch`` (wall-clock,
idle receives only, see ``nodes.Watchdog``) runs the RPDO deadline and the
heartbeat consumer (0x1016:01, CiA 301: armed by the first heartbeat of that node)
and keeps the heartbeat producer going. A lost consumer heartbeat sends EMCY
0x8130 and applies 0x6007 (abort connection option: 1 fault, 2 disable voltage,
3 quick stop) and 0x1029:01 (0 pre-operational if operational, 2 stopped); an RPDO
deadline is a fault with EMCY 0x8250 (drive-specific in real drives; ours faults).
"""

from __future__ import annotations

import threading

import can

from .. import cia301, sdo
from ..base import Frame, SimTiming
from ..cia301 import HEARTBEAT_BASE, NmtCommand, NmtState
from ..cia402 import (CONTROLWORD, MODE_CSP, MODES_DISPLAY, MODES_OF_OPERATION, PDO_INVALID, POSITION_ACTUAL,
                      STATUSWORD, TARGET_POSITION, Cia402Settings, State)
from .nodes import Watchdog

STATUSWORD_OF = {   # bit 9 remote; bit 4 voltage enabled; bit 12 in CSP: "drive follows the command value"
    State.NOT_READY_TO_SWITCH_ON: 0x0200,
    State.SWITCH_ON_DISABLED: 0x0240,
    State.READY_TO_SWITCH_ON: 0x0231,
    State.SWITCHED_ON: 0x0233,
    State.OPERATION_ENABLED: 0x1237,
    State.QUICK_STOP_ACTIVE: 0x0217,
    State.FAULT_REACTION_ACTIVE: 0x021F,
    State.FAULT: 0x0218,
}
RX_MAPPABLE = frozenset((CONTROLWORD, TARGET_POSITION, MODES_OF_OPERATION))
TX_MAPPABLE = frozenset((STATUSWORD, POSITION_ACTUAL, MODES_DISPLAY, 0x603F))
_SIZE = {"b": 1, "B": 1, "h": 2, "H": 2, "i": 4, "I": 4}
ERR_FOLLOWING = 0x8611
ERR_RPDO_TIMEOUT = 0x8250
ERR_HEARTBEAT = 0x8130
POWERED = (State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED)


def _objects(node_id: int) -> tuple[dict, dict, set]:
    """Default values, struct formats and read-only set of the dictionary."""
    fmt: dict[tuple[int, int], str] = {
        (0x1000, 0): "<I", (0x1001, 0): "<B", (0x1006, 0): "<I", (0x1016, 0): "<B", (0x1016, 1): "<I",
        (0x1017, 0): "<H", (0x1029, 0): "<B",
        (0x1029, 1): "<B", (0x6007, 0): "<h", (0x603F, 0): "<H", (CONTROLWORD, 0): "<H", (STATUSWORD, 0): "<H",
        (MODES_OF_OPERATION, 0): "<b", (MODES_DISPLAY, 0): "<b", (POSITION_ACTUAL, 0): "<i",
        (TARGET_POSITION, 0): "<i",
    }
    val: dict[tuple[int, int], int] = {k: 0 for k in fmt}
    val[(0x1000, 0)] = 0x00020192       # device type: CiA 402, servo drive
    val[(0x1029, 0)] = 1
    val[(0x1016, 0)] = 1
    val[(0x6007, 0)] = 1
    for n in range(4):
        for comm, mapping, base in ((0x1400, 0x1600, 0x200), (0x1800, 0x1A00, 0x180)):
            fmt[(comm + n, 1)], fmt[(comm + n, 2)], fmt[(comm + n, 5)] = "<I", "<B", "<H"
            val[(comm + n, 1)] = (base + 0x100 * n + node_id) | (PDO_INVALID if n else 0)
            val[(comm + n, 2)], val[(comm + n, 5)] = 255, 0
            for sub in range(9):
                fmt[(mapping + n, sub)] = "<B" if sub == 0 else "<I"
                val[(mapping + n, sub)] = 0
    ro = {(0x1000, 0), (0x1001, 0), (0x1016, 0), (0x1029, 0), (0x603F, 0), (STATUSWORD, 0), (MODES_DISPLAY, 0),
          (POSITION_ACTUAL, 0)}
    return val, fmt, ro


class SimCia402:
    def __init__(self, node_id: int, rad_per_turn: float, settings: Cia402Settings | None, timing: SimTiming) -> None:
        self.node_id = node_id
        self.rad_per_turn = rad_per_turn
        self.counts_per_rev = (settings or Cia402Settings()).counts_per_rev
        self.following_window = max(1, self.counts_per_rev // 4)   # counts
        self.lock = threading.Lock()
        self.commands = 0           # RPDOs received
        self.emcy_sent: list[int] = []
        self.transitions: list[State] = []
        self._reset()

    def _reset(self) -> None:
        self.od, self.fmt, self.ro = _objects(self.node_id)
        self.nmt = NmtState.PRE_OPERATIONAL
        self.state = State.NOT_READY_TO_SWITCH_ON
        self._pending: bytes | None = None
        self._last_cw = 0
        self._next_hb = 0.0
        self._syncs_without_rpdo: int | None = None   # None until the first RPDO
        self._out: list[can.Message] = []
        self._fault_code: int | None = None
        self.rpdo_watch = Watchdog(0.0)        # wall-clock RPDO deadline (0x1400:05)
        self.consumer = Watchdog(0.0)          # heartbeat consumer (0x1016:01)
        self._consumer_armed = False
        self.connection_losses = 0
        self._samples = 0
        self._watch_samples = -1
        self._hb_wall = 0.0

    # --- helpers ------------------------------------------------------------------------------
    def _set_state(self, state: State) -> None:
        if state is not self.state:
            self.state = state
            self.transitions.append(state)
        self.od[(STATUSWORD, 0)] = STATUSWORD_OF[state]

    def inject_fault(self, code: int = ERR_FOLLOWING) -> None:
        """Trip the drive as if it detected ``code`` (thread-safe; acts at the next SYNC)."""
        with self.lock:
            self._fault_code = code

    def _emcy(self, code: int, register: int) -> None:
        self.emcy_sent.append(code)
        self.od[(0x603F, 0)] = code
        self.od[(0x1001, 0)] = register
        self._out.append(cia301.encode_emcy(self.node_id, code, register))

    def _pdo(self, comm: int, mapping: int) -> tuple[int, bool, int, list[tuple[int, int, int]]]:
        cob = self.od[(comm, 1)]
        entries = []
        for sub in range(1, self.od[(mapping, 0)] + 1):
            e = self.od[(mapping, sub)]
            entries.append((e >> 16, (e >> 8) & 0xFF, e & 0xFF))
        return cob & 0x7FF, not cob & PDO_INVALID, self.od[(comm, 2)], entries

    def boot_frames(self) -> list[can.Message]:
        return [cia301.encode_heartbeat(self.node_id, NmtState.BOOTUP)]

    # --- frames in ------------------------------------------------------------------------------
    def handle(self, msg: can.Message, motor_rad: float) -> list[can.Message]:
        if msg.is_extended_id:
            return []
        aid = msg.arbitration_id
        if aid == cia301.NMT_ID:
            return self._on_nmt(msg)
        consumed = self.od[(0x1016, 1)]
        if consumed and aid == HEARTBEAT_BASE + (consumed >> 16 & 0x7F) and not msg.is_remote_frame and msg.dlc:
            self.consumer.feed()
            self._consumer_armed = True        # CiA 301: monitoring starts with the first heartbeat
            return []
        if aid == cia301.SDO_RX_BASE + self.node_id:
            return [self._on_sdo(msg)]
        if self.nmt == NmtState.OPERATIONAL:
            cob, valid, _, entries = self._pdo(0x1400, 0x1600)
            if valid and aid == cob and not msg.is_remote_frame:
                need = sum(bits for _, _, bits in entries) // 8
                if len(msg.data) >= need:
                    self._pending = bytes(msg.data)
                    self._syncs_without_rpdo = 0
                    self.commands += 1
                    self.rpdo_watch.feed()
        return []

    def _on_nmt(self, msg: can.Message) -> list[can.Message]:
        nmt = cia301.decode_nmt(msg)
        if nmt.node_id not in (0, self.node_id):
            return []
        if nmt.command == NmtCommand.START:
            self.nmt = NmtState.OPERATIONAL
        elif nmt.command == NmtCommand.STOP:
            self.nmt = NmtState.STOPPED
        elif nmt.command == NmtCommand.ENTER_PRE_OPERATIONAL:
            self.nmt = NmtState.PRE_OPERATIONAL
        elif nmt.command in (NmtCommand.RESET_NODE, NmtCommand.RESET_COMMUNICATION):
            self._reset()
            return self.boot_frames()
        return []

    def _on_sdo(self, msg: can.Message) -> can.Message:
        req = sdo.decode_request(msg)
        if isinstance(req, (sdo.Unsupported, sdo.Abort)):
            return sdo.encode_abort(self.node_id, 0, 0, 0x05040001, from_server=True)
        key = (req.index, req.subindex)
        if key not in self.fmt:
            code = 0x06090011 if any(i == req.index for i, _ in self.fmt) else 0x06020000
            return sdo.encode_abort(self.node_id, *key, code, from_server=True)
        fmt = self.fmt[key]
        size = _SIZE[fmt[-1]]
        if isinstance(req, sdo.UploadRequest):
            return sdo.encode_upload_response(self.node_id, *key, self.od[key].to_bytes(size, "little",
                                                                                      signed=fmt[-1].islower()))
        if key in self.ro:
            return sdo.encode_abort(self.node_id, *key, 0x06010002, from_server=True)
        if len(req.data) != size:
            return sdo.encode_abort(self.node_id, *key, 0x06070010, from_server=True)
        value = int.from_bytes(req.data, "little", signed=fmt[-1].islower())
        code = self._check_write(key, value)
        if code:
            return sdo.encode_abort(self.node_id, *key, code, from_server=True)
        self.od[key] = value
        return sdo.encode_download_response(self.node_id, *key)

    def _check_write(self, key: tuple[int, int], value: int) -> int:
        """CiA 301 PDO rules: remap only a disabled PDO with sub-index 0 at zero; mappable objects only."""
        index, sub = key
        for comm, mapping, mappable in ((0x1400, 0x1600, RX_MAPPABLE), (0x1800, 0x1A00, TX_MAPPABLE)):
            if mapping <= index < mapping + 4:
                valid = not self.od[(comm + index - mapping, 1)] & PDO_INVALID
                if valid:
                    return 0x08000022       # device state: PDO must be invalid while remapped
                if sub == 0:
                    if value > 8:
                        return 0x06090031
                    bits = sum(self.od[(index, s)] & 0xFF for s in range(1, value + 1))
                    if bits > 64:
                        return 0x06040042
                    return 0
                if self.od[(index, 0)] != 0:
                    return 0x08000022
                obj = value >> 16
                if value and (obj not in mappable or (value & 0xFF) not in (8, 16, 32)):
                    return 0x06040041
            if comm <= index < comm + 4 and sub == 2 and not (value <= 240 or value >= 254):
                return 0x06090030
        return 0

    # --- time ---------------------------------------------------------------------------------
    def command_rad(self, hold: float) -> float:
        if self.state is State.OPERATION_ENABLED and self.od[(MODES_OF_OPERATION, 0)] == MODE_CSP:
            return self.od[(TARGET_POSITION, 0)] * self.rad_per_turn / self.counts_per_rev
        return hold

    def _latch_rpdo(self) -> int | None:
        if self._pending is None:
            return None
        data, self._pending = self._pending, None
        _, _, _, entries = self._pdo(0x1400, 0x1600)
        off = 0
        for index, sub, bits in entries:
            n = bits // 8
            fmt = self.fmt[(index, sub)]
            self.od[(index, sub)] = int.from_bytes(data[off:off + n], "little", signed=fmt[-1].islower())
            off += n
        return self.od[(CONTROLWORD, 0)]

    def _step(self, cw: int) -> None:
        s = self.state
        rising_reset = cw & 0x80 and not self._last_cw & 0x80
        self._last_cw = cw
        shutdown, switch_on, enable = (cw & 0x87) == 0x06, (cw & 0x8F) == 0x07, (cw & 0x8F) == 0x0F
        disable_voltage, quick_stop = (cw & 0x82) == 0x00, (cw & 0x86) == 0x02
        if s is State.NOT_READY_TO_SWITCH_ON:
            self._set_state(State.SWITCH_ON_DISABLED)
        elif s is State.FAULT_REACTION_ACTIVE:
            self._set_state(State.FAULT)
        elif s is State.FAULT:
            if rising_reset:
                self._set_state(State.SWITCH_ON_DISABLED)
                self._emcy(0x0000, 0)
        elif s is State.SWITCH_ON_DISABLED:
            if shutdown:
                self._set_state(State.READY_TO_SWITCH_ON)
        elif s is State.READY_TO_SWITCH_ON:
            if switch_on or enable:
                self._set_state(State.SWITCHED_ON)
            elif disable_voltage or quick_stop:
                self._set_state(State.SWITCH_ON_DISABLED)
        elif s is State.SWITCHED_ON:
            if enable:
                self._set_state(State.OPERATION_ENABLED)
            elif shutdown:
                self._set_state(State.READY_TO_SWITCH_ON)
            elif disable_voltage or quick_stop:
                self._set_state(State.SWITCH_ON_DISABLED)
        elif s is State.OPERATION_ENABLED:
            if switch_on:
                self._set_state(State.SWITCHED_ON)
            elif shutdown:
                self._set_state(State.READY_TO_SWITCH_ON)
            elif disable_voltage:
                self._set_state(State.SWITCH_ON_DISABLED)
            elif quick_stop:
                self._set_state(State.QUICK_STOP_ACTIVE)
        elif s is State.QUICK_STOP_ACTIVE:
            self._set_state(State.SWITCH_ON_DISABLED)   # quick stop option 2: stop, then disabled

    def _trip(self, code: int, register: int = 0x01) -> None:
        if self.state not in (State.FAULT, State.FAULT_REACTION_ACTIVE):
            self._set_state(State.FAULT_REACTION_ACTIVE)
            self._emcy(code, register)

    # --- a host that is gone ------------------------------------------------------------------
    def _consumer_timeout_s(self) -> float:
        return (self.od[(0x1016, 1)] & 0xFFFF) / 1e3 if self.od[(0x1016, 1)] else 0.0

    def _connection_lost(self, settle: bool) -> None:
        """Heartbeat consumer timeout: EMCY 0x8130, then 0x6007 and 0x1029:01. ``settle``:
        no SYNC will step the state machine (wall-clock path), so end in the final state."""
        self.connection_losses += 1
        action = self.od[(0x6007, 0)]
        if action == 1:
            self._trip(ERR_HEARTBEAT, 0x11)
            if settle:
                self._set_state(State.FAULT)
        else:
            self._emcy(ERR_HEARTBEAT, 0x11)
            if action == 2 and self.state in POWERED + (State.QUICK_STOP_ACTIVE,):
                self._set_state(State.SWITCH_ON_DISABLED)
            elif action == 3 and self.state is State.OPERATION_ENABLED:
                self._set_state(State.SWITCH_ON_DISABLED if settle else State.QUICK_STOP_ACTIVE)
            elif action == 3 and self.state in POWERED:
                self._set_state(State.SWITCH_ON_DISABLED)
        behaviour = self.od[(0x1029, 1)]
        if behaviour == 0 and self.nmt == NmtState.OPERATIONAL:
            self.nmt = NmtState.PRE_OPERATIONAL
        elif behaviour == 2:
            self.nmt = NmtState.STOPPED

    @property
    def watch_period_s(self) -> float | None:
        periods = [w.poll_period_s() for w in (self.rpdo_watch, self.consumer)]
        return min((p for p in periods if p), default=None)

    def watch(self, now: float, idle: bool) -> list[can.Message]:
        """Wall-clock, from the rig's serve loop (see the module docstring)."""
        self.rpdo_watch.timeout_s = self.od[(0x1400, 5)] / 1e3
        self.consumer.timeout_s = self._consumer_timeout_s()
        operational = self.nmt == NmtState.OPERATIONAL
        if self.rpdo_watch.on_watch(now, idle, operational and self._syncs_without_rpdo is not None
                                    and self.state in POWERED):
            self._trip(ERR_RPDO_TIMEOUT, 0x11)
            self._set_state(State.FAULT)
        if self.consumer.on_watch(now, idle, self._consumer_armed and self.nmt != NmtState.STOPPED):
            self._connection_lost(settle=True)
        self.od[(STATUSWORD, 0)] = STATUSWORD_OF[self.state]
        out, self._out = self._out, []
        hb = self.od[(0x1017, 0)] / 1e3
        if self._samples != self._watch_samples:
            self._watch_samples, self._hb_wall = self._samples, now
        elif hb and now - self._hb_wall >= hb:
            self._hb_wall = now
            out.append(cia301.encode_heartbeat(self.node_id, self.nmt))
        return out

    def sample(self, t: float, motor_rad: float, motor_vel: float) -> list[can.Message]:
        self._samples += 1
        self.consumer.timeout_s = self._consumer_timeout_s()
        if self.consumer.on_sample(t, self._consumer_armed and self.nmt != NmtState.STOPPED):
            self._connection_lost(settle=False)
        actual = round(motor_rad / self.rad_per_turn * self.counts_per_rev)
        self.od[(POSITION_ACTUAL, 0)] = actual
        self.od[(MODES_DISPLAY, 0)] = self.od[(MODES_OF_OPERATION, 0)]
        with self.lock:
            injected, self._fault_code = self._fault_code, None
        if self.nmt == NmtState.OPERATIONAL:
            cw = self._latch_rpdo()
            self._step(self.od[(CONTROLWORD, 0)] if cw is None else cw)
            if injected is not None:
                self._trip(injected, 0x21 if injected == ERR_FOLLOWING else 0x01)
            # RPDO deadline, counted in SYNC cycles of 0x1006 (a pause of the whole machine, which
            # freezes host and rig alike, is no missing RPDO)
            deadline_us, cycle_us = self.od[(0x1400, 5)] * 1000, self.od[(0x1006, 0)]
            if self._syncs_without_rpdo is not None:
                self._syncs_without_rpdo += 1
                if (deadline_us and cycle_us and self._syncs_without_rpdo * cycle_us > deadline_us
                        and self.state in (State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED)):
                    self._trip(ERR_RPDO_TIMEOUT, 0x11)
            if (self.state is State.OPERATION_ENABLED
                    and abs(self.od[(TARGET_POSITION, 0)] - actual) > self.following_window):
                self._trip(ERR_FOLLOWING, 0x21)
        elif self.state is State.NOT_READY_TO_SWITCH_ON:
            self._set_state(State.SWITCH_ON_DISABLED)
        self.od[(STATUSWORD, 0)] = STATUSWORD_OF[self.state]
        out, self._out = self._out, []
        if self.nmt == NmtState.OPERATIONAL:
            cob, valid, ttype, entries = self._pdo(0x1800, 0x1A00)
            if valid and 1 <= ttype <= 240 and entries:
                data = b"".join(self.od[(i, s)].to_bytes(bits // 8, "little", signed=self.fmt[(i, s)][-1].islower())
                                for i, s, bits in entries)
                out.append(Frame(arbitration_id=cob, is_extended_id=False, data=data))
        hb = self.od[(0x1017, 0)] / 1e3
        if hb and t + 1e-9 >= self._next_hb:
            self._next_hb = max(self._next_hb + hb, t)
            out.append(cia301.encode_heartbeat(self.node_id, self.nmt))
        return out


__all__ = ["SimCia402", "STATUSWORD_OF"]
