"""What is on a CAN bus: a bounded tally of the frames heard, the nodes they reveal and the
read-only requests `bowdend scan --active` sends. Pure (no I/O, no clock): the caller feeds
frames and says how long it listened.

Nodes are told apart by the frames they produce (CiA 301 and ODrive CANSimple share the 11-bit
id space, so the id alone never decides):
- CANopen heartbeat / boot-up / node-guarding reply: COB-ID 0x700 + node (1..127), DLC 1, byte 0
  the NMT state (0x00 boot-up, 0x04 stopped, 0x05 operational, 0x7F pre-operational; bit 7 is
  the node-guarding toggle).
- ODrive heartbeat: id node << 5 | 0x01 (node 0..63), DLC 8: Axis_Error u32 @0, Axis_State u8 @4,
  Procedure_Result u8 @5, Trajectory_Done bit 0 of byte 6 (firmware 0.6). A frame there counts
  as one only when byte 4 is a known axis state and the id is no PDO/SDO of a CANopen node heard.
- Answers to the --active requests: SDO upload of 0x1000 (device type) on 0x580 + node, and
  ODrive Get_Version on node << 5.

Memory is bounded: every 11-bit id has one small entry (at most 2048), at most
``MAX_EXTENDED`` 29-bit ids are tracked and the frames of the others only counted.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import can

from . import cia301, sdo
from .errors import MalformedFrame
from .odrive import codec as odrive

MAX_EXTENDED = 256
DEVICE_TYPE = 0x1000

# ODrive CANSimple command ids (firmware 0.6 message table).
ODRIVE_CMDS: dict[int, str] = {
    0x00: "Get_Version", 0x01: "Heartbeat", 0x02: "Estop", 0x03: "Get_Error", 0x04: "RxSdo", 0x05: "TxSdo",
    0x06: "Address", 0x07: "Set_Axis_State", 0x09: "Get_Encoder_Estimates", 0x0B: "Set_Controller_Mode",
    0x0C: "Set_Input_Pos", 0x0D: "Set_Input_Vel", 0x0E: "Set_Input_Torque", 0x0F: "Set_Limits",
    0x11: "Set_Traj_Vel_Limit", 0x12: "Set_Traj_Accel_Limits", 0x13: "Set_Traj_Inertia", 0x14: "Get_Iq",
    0x15: "Get_Temperature", 0x16: "Reboot", 0x17: "Get_Bus_Voltage_Current", 0x18: "Clear_Errors",
    0x19: "Set_Absolute_Position", 0x1A: "Set_Pos_Gain", 0x1B: "Set_Vel_Gains", 0x1C: "Get_Torques",
    0x1D: "Get_Powers", 0x1F: "Enter_DFU_Mode",
}
# ODrive ProcedureResult (firmware 0.6), the heartbeat's byte 5.
PROCEDURE_RESULTS: dict[int, str] = {
    0: "SUCCESS", 1: "BUSY", 2: "CANCELLED", 3: "DISARMED", 4: "NO_RESPONSE", 5: "POLE_PAIR_CPR_MISMATCH",
    6: "PHASE_RESISTANCE_OUT_OF_RANGE", 7: "PHASE_INDUCTANCE_OUT_OF_RANGE", 8: "UNBALANCED_PHASES",
    9: "INVALID_MOTOR_TYPE", 10: "ILLEGAL_HALL_STATE", 11: "TIMEOUT", 12: "HOMING_WITHOUT_ENDSTOP",
    13: "INVALID_STATE", 14: "NOT_CALIBRATED", 15: "NOT_CONVERGING",
}
# CiA 301 predefined connection set: function code base -> name (node id in the low 7 bits).
CANOPEN_FUNCTIONS: dict[int, str] = {
    0x080: "EMCY", 0x180: "TPDO1", 0x200: "RPDO1", 0x280: "TPDO2", 0x300: "RPDO2", 0x380: "TPDO3",
    0x400: "RPDO3", 0x480: "TPDO4", 0x500: "RPDO4", 0x580: "SDO response", 0x600: "SDO request",
    0x700: "heartbeat",
}
BROADCAST_IDS = {cia301.NMT_ID: "NMT", cia301.SYNC_ID: "SYNC", 0x100: "TIME"}
NMT_STATES = {int(s) for s in cia301.NmtState}
# UNDEFINED (0) is a request value no running axis reports; a zero byte 4 is common in other frames.
AXIS_STATES = {int(s) for s in odrive.AxisState} - {int(odrive.AxisState.UNDEFINED)}
# ODrive nodes whose Get_Version id is NMT, SYNC or TIME: asked only once their heartbeat was heard.
ODRIVE_UNSAFE_UNSEEN = frozenset({0, 4, 8})


@dataclass
class IdStats:
    """One CAN id: how many frames (data and remote), the last data frame, a boot-up seen."""
    frames: int = 0
    rtr: int = 0
    dlc: int = 0
    data: bytes = b""
    boot_up: bool = False

    def classic(self, n: int) -> bool:
        """The last data frame is a classic frame of exactly ``n`` bytes (a DLC that disagrees with
        the data, or a CAN FD frame, is none)."""
        return self.dlc == n == len(self.data)


def _key(msg: can.Message) -> tuple[int, bool, bool, bytes]:
    return msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, b"" if msg.is_remote_frame else bytes(msg.data)


def _hex(can_id: int, extended: bool) -> str:
    return f"0x{can_id:08X}" if extended else f"0x{can_id:03X}"


@dataclass
class Tally:
    """Every frame heard, by id (bounded; see the module docstring)."""
    ids: dict[int, IdStats] = field(default_factory=dict)         # 11-bit ids
    extended: dict[int, IdStats] = field(default_factory=dict)    # 29-bit ids, at most MAX_EXTENDED
    frames: int = 0
    error_frames: int = 0
    untracked: int = 0          # frames of 29-bit ids beyond MAX_EXTENDED
    echoed: int = 0             # our own requests heard back (interfaces that loop them back)
    probed_canopen: set[int] = field(default_factory=set)
    probed_odrive: set[int] = field(default_factory=set)
    _sent: Counter = field(default_factory=Counter)

    def sent(self, msg: can.Message) -> None:
        """A request we sent: one identical frame heard after it is its echo, not a node's."""
        self._sent[_key(msg)] += 1

    def feed(self, msg: can.Message) -> None:
        if self._sent:
            k = _key(msg)
            if self._sent[k] > 0:
                self._sent[k] -= 1
                if not self._sent[k]:
                    del self._sent[k]
                self.echoed += 1
                return
        self.frames += 1
        if msg.is_error_frame:
            self.error_frames += 1
            return
        if msg.is_extended_id:
            table = self.extended
            if msg.arbitration_id not in table and len(table) >= MAX_EXTENDED:
                self.untracked += 1
                return
        else:
            table = self.ids
        s = table.get(msg.arbitration_id)
        if s is None:
            s = table[msg.arbitration_id] = IdStats()
        s.frames += 1
        if msg.is_remote_frame:
            s.rtr += 1
            return
        s.dlc = msg.dlc
        s.data = bytes(msg.data[:8])
        if s.classic(1) and s.data[0] == 0:
            s.boot_up = True

    # --- what the frames reveal -----------------------------------------------------------

    def _data(self, can_id: int) -> IdStats | None:
        s = self.ids.get(can_id)
        return s if s is not None and s.frames > s.rtr else None

    def canopen_heartbeats(self) -> dict[int, IdStats]:
        out = {}
        for node in range(1, 128):
            s = self._data(cia301.HEARTBEAT_BASE + node)
            if s is not None and s.classic(1) and s.data[0] & 0x7F in NMT_STATES:
                out[node] = s
        return out

    def canopen_sdo(self, known: set[int]) -> dict[int, dict[str, Any]]:
        """SDO answers (0x580 + node) of nodes we asked or that send heartbeats."""
        out: dict[int, dict[str, Any]] = {}
        for node in sorted(known | self.probed_canopen):
            s = self._data(cia301.SDO_TX_BASE + node)
            if s is None or not s.classic(8):
                continue
            try:
                r = sdo.decode_response(can.Message(arbitration_id=cia301.SDO_TX_BASE + node, data=s.data,
                                                    is_extended_id=False))
            except MalformedFrame:
                continue
            if not isinstance(r, (sdo.UploadResponse, sdo.Abort)) or (r.index, r.subindex) != (DEVICE_TYPE, 0):
                continue        # not the answer to our request (0x580 + node is also ODrive 44-47's)
            if isinstance(r, sdo.Abort):
                out[node] = {"sdo_abort": f"0x{r.code:08X} ({r.name})"}
            elif r.data is not None:
                value = int.from_bytes(r.data, "little")
                out[node] = {"device_type": f"0x{value:08X}", "profile": value & 0xFFFF}
            else:
                out[node] = {"device_type": None}       # a segmented upload started: the node is there
        return out

    def _canopen_owner(self, can_id: int, canopen: set[int]) -> str | None:
        node, base = can_id & 0x7F, can_id & 0x780
        if node in canopen and base in CANOPEN_FUNCTIONS:
            return f"canopen {node} {CANOPEN_FUNCTIONS[base]}"
        return None

    def odrive_heartbeats(self, canopen: set[int]) -> dict[int, odrive.Heartbeat]:
        out = {}
        for node in range(64):
            can_id = odrive.arbitration_id(node, odrive.Cmd.HEARTBEAT)
            s = self._data(can_id)
            if s is None or not s.classic(8) or s.data[4] not in AXIS_STATES or self._canopen_owner(can_id, canopen):
                continue
            out[node] = odrive.decode_heartbeat(can.Message(arbitration_id=can_id, data=s.data, is_extended_id=False))
        return out

    def odrive_versions(self, known: set[int], canopen: set[int]) -> dict[int, odrive.Version]:
        """Get_Version answers of ODrives heard or asked, on ids no CANopen node heard owns (node << 5
        is also the EMCY, PDO or SDO id of CANopen nodes 0x20, 0x40, 0x60)."""
        out = {}
        for node in sorted(known | self.probed_odrive):
            can_id = odrive.arbitration_id(node, odrive.Cmd.GET_VERSION)
            s = self._data(can_id)
            if (s is not None and s.classic(8) and s.data[7] in (0, 1) and can_id not in BROADCAST_IDS
                    and not self._canopen_owner(can_id, canopen)):
                out[node] = odrive.decode_version(can.Message(arbitration_id=can_id, data=s.data,
                                                              is_extended_id=False))
        return out

    def report(self, window_s: float) -> dict[str, Any]:
        """The nodes and ids heard in ``window_s`` seconds, as plain data (the --json output)."""
        window = max(window_s, 1e-9)
        hb = self.canopen_heartbeats()
        sdo_answers = self.canopen_sdo(set(hb))
        canopen = set(hb) | set(sdo_answers)
        ohb = self.odrive_heartbeats(canopen)
        versions = self.odrive_versions(set(ohb), canopen)
        nodes: list[dict[str, Any]] = []
        for node in sorted(canopen):
            s = hb.get(node)
            entry: dict[str, Any] = {"protocol": "canopen", "node_id": node}
            if s is not None:
                state = s.data[0] & 0x7F
                entry.update(state=cia301.NmtState(state).name, state_code=state, boot_up_seen=s.boot_up,
                             heartbeat_hz=round((s.frames - s.rtr) / window, 3))
            else:
                entry.update(state=None, heartbeat_hz=0.0)
            entry.update(sdo_answers.get(node, {}))
            nodes.append(entry)
        for node in sorted(set(ohb) | set(versions)):
            entry = {"protocol": "odrive", "node_id": node}
            h = ohb.get(node)
            if h is not None:
                s = self.ids[odrive.arbitration_id(node, odrive.Cmd.HEARTBEAT)]
                entry.update(axis_state=_axis_state(h.axis_state), axis_error=h.axis_error,
                             errors=odrive.error_names(h.axis_error),
                             procedure_result=PROCEDURE_RESULTS.get(h.procedure_result, str(h.procedure_result)),
                             trajectory_done=h.trajectory_done, heartbeat_hz=round((s.frames - s.rtr) / window, 3))
            else:
                entry.update(axis_state=None, heartbeat_hz=0.0)
            v = versions.get(node)
            if v is not None:
                entry["version"] = {"hw": ".".join(map(str, v.hw_version)), "fw": ".".join(map(str, v.fw_version)),
                                    "unreleased": v.unreleased, "protocol": v.protocol_version}
            nodes.append(entry)
        ids = []
        for ext, table in ((False, self.ids), (True, self.extended)):
            for can_id in sorted(table):
                s = table[can_id]
                owner = None if ext else self.owner(can_id, canopen, set(ohb) | set(versions))
                ids.append({"id": _hex(can_id, ext), "extended": ext, "frames": s.frames, "rtr": s.rtr,
                            "hz": round(s.frames / window, 3), "dlc": s.dlc, "owner": owner})
        return {"window_s": round(window_s, 6), "frames": self.frames, "error_frames": self.error_frames,
                "untracked_frames": self.untracked, "echoed": self.echoed, "nodes": nodes, "ids": ids}

    def owner(self, can_id: int, canopen: set[int], odrives: set[int]) -> str | None:
        """Whose frame an 11-bit id is, as far as the nodes heard tell; None: unknown."""
        if can_id in BROADCAST_IDS:
            return BROADCAST_IDS[can_id]
        who = self._canopen_owner(can_id, canopen)
        if who is None:
            node, cmd = odrive.split_id(can_id)
            if node in odrives:
                who = f"odrive {node} {ODRIVE_CMDS.get(cmd, f'cmd 0x{cmd:02X}')}"
        return who


def _axis_state(state: int) -> str:
    try:
        return odrive.AxisState(state).name
    except ValueError:
        return str(state)


# --- --active: read-only requests ------------------------------------------------------------

@dataclass
class Probes:
    frames: list[can.Message]
    canopen: set[int]           # nodes asked for 0x1000 (SDO) or their state (node guarding)
    odrive: set[int]            # nodes asked for Get_Version
    skipped: list[str]          # what was not asked, and why


def plan_probes(tally: Tally) -> Probes:
    """Requests that read and change nothing, each on an id no node heard would take as a command:
    ODrive Get_Version (RTR) to nodes 0..63; CANopen SDO upload of 0x1000:00 (device type) to
    nodes 1..127, or node guarding (RTR on 0x700 + node) where 0x600 + node is a command of an
    ODrive heard; neither where both ids are. No NMT command: it would change the nodes' state."""
    canopen_seen = set(tally.canopen_heartbeats())
    odrives = set(tally.odrive_heartbeats(canopen_seen))
    frames: list[can.Message] = []
    skipped: list[str] = []
    probes = Probes(frames, set(), set(), skipped)
    for node in range(64):
        if node in ODRIVE_UNSAFE_UNSEEN and node not in odrives:
            skipped.append(f"odrive {node} Get_Version (its id is {BROADCAST_IDS[node << 5]}; no heartbeat heard)")
            continue
        frames.append(odrive.encode_get_version_request(node))
        probes.odrive.add(node)
    for node in range(1, 128):
        sdo_req, guard = cia301.SDO_RX_BASE + node, cia301.HEARTBEAT_BASE + node
        if sdo_req >> 5 not in odrives:
            frames.append(sdo.encode_upload_request(node, DEVICE_TYPE, 0))
        elif guard >> 5 not in odrives:
            frames.append(can.Message(arbitration_id=guard, is_extended_id=False, is_remote_frame=True, dlc=1))
        else:
            skipped.append(f"canopen {node} (0x{sdo_req:03X} and 0x{guard:03X} are commands of odrives heard)")
            continue
        probes.canopen.add(node)
    return probes
