"""Several cables in one loop (issue 19): step_ns for 1, 2, 4 and 8 axes at 1 kHz, what each
extra axis adds, and the cyclic bus load of each configuration.

- ``null``: every axis's ODrive + CiA 406 pair on :class:`MultiNullBus` (canned replies to
  every SYNC for every node, no copies, no rig): the loop's own cost per axis.
- ``sim``: the simulated rig of every axis (one RigSet, inline) on python-can virtual buses,
  the axes on one bus, or spread over two (``--buses 2``): the real `bowdend run` of N cables.

Each with the MCAP log on (the default process writer) unless ``--no-log``. Runs of the axis
counts are interleaved (1, 2, 4, 8, 1, 2, ...) so drift of the shared machine hits all alike;
medians of ``--runs``. The per-axis cost is the slope of a least-squares line through the
medians of p50 step_ns over the axis counts. Nothing here asserts timing.

    python -m tests.bench.bench_axes [--quick] [--seconds 8] [--runs 3] [--json out.json]
"""

from __future__ import annotations

import argparse
import os
import shutil
from collections import deque
from typing import Any

import can
import numpy as np

from bowdend import config
from bowdend.drivers import cia301, cia406, odrive
from bowdend.runtime import bustopo, runner
from bowdend.runtime.daemon import Daemon
from tests.bench import common

COUNTS = (1, 2, 4, 8)


def axes_yaml(n: int, buses: int = 1, channel: str = "bench-axes") -> str:
    """N cables: ODrive nodes 48.. and CiA 406 encoders 1.. (no CAN id is shared), each its own
    sine, spread round-robin over ``buses`` virtual channels."""
    lines = [f"can: {{interface: virtual, channel: {channel}-0}}", "sim: {enabled: true}", "axes:"]
    for i in range(n):
        lines += [f"  - name: a{i}", f"    motor: {{protocol: odrive, node_id: {48 + i}}}",
                  f"    joint: {{protocol: cia406, node_id: {1 + i}}}",
                  f"    reference: {{kind: sine, amplitude: {0.1 + 0.02 * i:.2f}, frequency: {0.3 + 0.1 * i:.1f}}}"]
        if i % buses:
            lines.append(f"    can: {{interface: virtual, channel: {channel}-{i % buses}}}")
    return "\n".join(lines) + "\n"


def axes_cfg(n: int, buses: int = 1, log: bool = True) -> Any:
    ch = f"bench-axes-{os.getpid()}-{next(common._channels)}"
    cfg = config.parse(axes_yaml(n, buses, ch), "<bench>")
    return config.override(cfg, [] if log else ["log.path=null"])


class MultiNullBus(can.BusABC):
    """:class:`tests.bench.common.NullBus` for N axes: each SYNC queues every axis's encoder
    estimate and TPDO (heartbeats every ``hb_every`` SYNCs); a SET_AXIS_STATE sets that
    node's heartbeat. Built once, handed out again and again."""

    def __init__(self, cfg: Any, hb_every: int = 100, **kwargs: Any) -> None:
        super().__init__(channel="null", **kwargs)
        self.channel_info = "null"
        self._per_sync: list[can.Message] = []
        self._hb: dict[int, list[can.Message]] = {}
        self._states: dict[int, tuple[int, can.Message, can.Message]] = {}
        for ax in cfg.axes:
            m, j = ax.cfg.motor, ax.cfg.joint
            self._per_sync += [odrive.encode_encoder_estimates(m.node_id, 0.0, 0.0), cia406.encode_position(j.node_id, 0)]
            idle = odrive.encode_heartbeat(m.node_id, 0, odrive.AxisState.IDLE)
            cl = odrive.encode_heartbeat(m.node_id, 0, odrive.AxisState.CLOSED_LOOP_CONTROL)
            self._hb[m.node_id] = [idle, cia301.encode_heartbeat(j.node_id, cia301.NmtState.OPERATIONAL)]
            self._states[odrive.arbitration_id(m.node_id, odrive.Cmd.SET_AXIS_STATE)] = (m.node_id, idle, cl)
        self._q: deque[can.Message] = deque()
        self.hb_every = hb_every
        self.syncs = 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        cid = msg.arbitration_id
        if cid == cia301.SYNC_ID:
            self.syncs += 1
            self._q.extend(self._per_sync)
            if self.syncs % self.hb_every == 1:
                for hb in self._hb.values():
                    self._q.extend(hb)
        elif cid in self._states:
            node, idle, cl = self._states[cid]
            hb = cl if msg.data[0] == odrive.AxisState.CLOSED_LOOP_CONTROL else idle
            self._hb[node][0] = hb
            self._q.append(hb)

    def _recv_internal(self, timeout: float | None):
        q = self._q
        return (q.popleft() if q else None), False


def run_null(n: int, seconds: float, log: bool) -> dict:
    # the null bus answers SYNC: make the loop send it every tick as for the in-process sim
    cfg = config.override(axes_cfg(n, log=log), ["sim.enabled=false", "loop.sync=always"])
    return _run(cfg, seconds, log, bus=MultiNullBus(cfg))


def run_sim(n: int, seconds: float, log: bool, buses: int = 1) -> dict:
    return _run(axes_cfg(n, buses, log), seconds, log)


def _run(cfg: Any, seconds: float, log: bool, bus: can.BusABC | None = None) -> dict:
    tmp = common.tmpdir()
    path = os.path.join(tmp, "axes.mcap") if log else None
    seen: dict[str, Daemon] = {}
    la = common.loadavg()
    try:
        if bus is None:
            r = runner.run(cfg, duration=seconds, log_path=path, attach=lambda d: seen.setdefault("d", d))
        else:
            d = Daemon(cfg, bus, duration=seconds, log_path=path)
            seen["d"] = d
            r = d.run()
            bus.shutdown()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    d = seen["d"]
    steps = common.daemon_steps(d)[-max(1, r.running_ticks):]
    return {"axes": len(cfg.axes), "p50_us": float(np.percentile(steps, 50)) / 1e3,
            "p99_us": float(np.percentile(steps, 99)) / 1e3, "missed": r.missed, "fault": r.fault,
            "running_ticks": r.running_ticks, "loadavg": la}


def bus_loads(counts: tuple[int, ...] = COUNTS, bitrate: int = 1_000_000) -> list[dict]:
    """Cyclic load of each bus of each configuration, as the start-up check computes it."""
    out = []
    for n in counts:
        for buses in (1, 2):
            if buses > n:
                continue
            cfg = config.parse(axes_yaml(n, buses).replace("interface: virtual", "interface: socketcan"), "<bench>")
            for s in bustopo.plan(cfg):
                share, fps = bustopo.load(s, cfg)
                out.append({"axes": n, "buses": buses, "bus": s.args.get("channel"), "frames_per_s": fps,
                            "share": share, "bitrate": bitrate, "fits": share <= cfg.safety.max_bus_load})
    return out


def slope(rows: list[dict], key: str) -> float:
    x = np.array([r["axes"] for r in rows], dtype=float)
    y = np.array([r[key] for r in rows], dtype=float)
    return float(np.polyfit(x, y, 1)[0]) if len(set(x)) > 1 else float("nan")


def run(quick: bool = False, seconds: float = 8.0, runs: int = 3, log_on: bool = True, buses: int = 1,
        log=print) -> dict:
    common.quiet_events()
    seconds, runs = (3.0, 1) if quick else (seconds, runs)
    raw: dict[str, dict[int, list[dict]]] = {"null": {n: [] for n in COUNTS}, "sim": {n: [] for n in COUNTS}}
    for k in range(runs):
        for n in COUNTS:                 # interleaved: 1, 2, 4, 8, 1, 2, ...
            log(f"  run {k + 1}/{runs}: {n} axes")
            raw["null"][n].append(run_null(n, seconds, log_on))
            raw["sim"][n].append(run_sim(n, seconds, log_on, buses))
    table: dict[str, list[dict]] = {}
    for kind, by_n in raw.items():
        table[kind] = [{"axes": n, "p50_us": common.med(r["p50_us"] for r in rs),
                        "p99_us": common.med(r["p99_us"] for r in rs),
                        "missed": common.med(r["missed"] for r in rs),
                        "faults": [r["fault"] for r in rs if r["fault"]], "loadavg": rs[0]["loadavg"]}
                       for n, rs in by_n.items()]
    return {"header": common.header(), "seconds": seconds, "runs": runs, "log": log_on, "buses": buses,
            "table": table, "raw": raw, "bus_load": bus_loads(),
            "per_axis_us": {k: slope(v, "p50_us") for k, v in table.items()},
            "per_axis_p99_us": {k: slope(v, "p99_us") for k, v in table.items()}}


def rows(res: dict) -> list[dict]:
    out = []
    for kind, table in res["table"].items():
        what = "loop alone (canned replies)" if kind == "null" else "simulated rig (RigSet inline)"
        for r in table:
            out.append({"bench": "axes", "what": f"{r['axes']} axes, {what}, 1 kHz, log {'on' if res['log'] else 'off'}: "
                        "step_ns p50/p99, missed", "value": f"{r['p50_us']:.1f}/{r['p99_us']:.1f} us, "
                        f"{r['missed']:.0f} missed, {len(r['faults'])} faults", "loadavg": r["loadavg"]})
    for b in res["bus_load"]:
        out.append({"bench": "axes", "what": f"bus load, {b['axes']} axes on {b['buses']} bus(es), {b['bus']}",
                    "value": f"{b['frames_per_s']} frames/s, {b['share']:.1%} of 1 Mbit/s", "loadavg": ""})
    return out


def targets(res: dict) -> list[dict]:
    t = res["per_axis_us"]["null"]
    return [{"target": "each extra axis adds ≤ 8 µs p50 step_ns (loop alone, 1-8 axes, least-squares slope)",
             "value": f"{t:.1f} µs (p99 slope {res['per_axis_p99_us']['null']:.1f} µs)", "holds": t <= 8.0}]


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--no-log", action="store_true")
    ap.add_argument("--buses", type=int, default=1)
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    res = run(a.quick, a.seconds, a.runs, not a.no_log, a.buses)
    print(f"step_ns at 1 kHz, medians of {res['runs']} run(s) of {res['seconds']:g} s, "
          f"log {'on' if res['log'] else 'off'}")
    print("| bus | axes | p50 µs | p99 µs | missed | faults |\n|---|---|---|---|---|---|")
    for kind, table in res["table"].items():
        for r in table:
            print(f"| {kind} | {r['axes']} | {r['p50_us']:.1f} | {r['p99_us']:.1f} | {r['missed']:.0f} | "
                  f"{len(r['faults'])} |")
    for kind in res["table"]:
        print(f"per extra axis ({kind}): p50 {res['per_axis_us'][kind]:.1f} µs, "
              f"p99 {res['per_axis_p99_us'][kind]:.1f} µs")
    print("\n| axes | buses | bus | frames/s | load of 1 Mbit/s | fits max_bus_load |\n|---|---|---|---|---|---|")
    for b in res["bus_load"]:
        print(f"| {b['axes']} | {b['buses']} | {b['bus']} | {b['frames_per_s']} | {b['share']:.1%} | "
              f"{'yes' if b['fits'] else 'NO'} |")
    for t in targets(res):
        print(f"| {t['target']} | {t['value']} | {'yes' if t['holds'] else 'NO'} |")
    if a.json:
        import json
        from pathlib import Path
        Path(a.json).write_text(json.dumps(res, indent=2, default=float))
    return res


if __name__ == "__main__":
    main()
