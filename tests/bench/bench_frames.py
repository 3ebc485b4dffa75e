"""What log.frames costs the loop thread per tick (#20), without the noise of a whole run: the
tick's drain and send through FrameIO with and without recording (FrameIO.record), and the
batch the tick hands to the log writer process (Buses.log_frames: frames.pack + ProcFrames).

    python -m tests.bench.bench_frames [--rx 2] [--tx 2] [--n 20000]

A tick of the embedded default receives 2 frames and sends 2 (measured in its logs: 2.05 rx
and 2.0 tx per tick). Prints ns per tick, best of 7 rounds of ``--n`` ticks each.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import can
import structlog

from bowdend.log import schema
from bowdend.log.frames import FrameBus
from bowdend.log.proc import ProcessLogWriter
from bowdend.runtime.canio import FrameIO


class _Bus:
    """A bus with ``rx`` frames waiting at each drain and sends that cost nothing."""

    def __init__(self, frames: list[can.Message]) -> None:
        self.frames, self.i = frames, 0

    def recv(self, timeout=None):
        i = self.i
        if i < len(self.frames):
            self.i = i + 1
            return self.frames[i]
        self.i = 0
        return None

    def send(self, msg, timeout=None):
        return None


def _best(fn, n: int) -> float:
    best = float("inf")
    for _ in range(7):
        t0 = time.perf_counter_ns()
        fn(n)
        best = min(best, (time.perf_counter_ns() - t0) / n)
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rx", type=int, default=2)
    ap.add_argument("--tx", type=int, default=2)
    ap.add_argument("--n", type=int, default=20000)
    a = ap.parse_args(argv)
    rx = [can.Message(timestamp=time.time(), arbitration_id=0x181 + i, data=bytes(8), is_extended_id=False)
          for i in range(a.rx)]
    tx = [can.Message(arbitration_id=0x2C + i, data=bytes(8), is_extended_id=False) for i in range(a.tx)]
    log = structlog.get_logger()
    routes = {m.arbitration_id: (lambda m: None) for m in rx}
    rows = []
    for name, on in (("off", False), ("on", True)) * 2:     # twice, interleaved
        io = FrameIO(_Bus(rx), routes, log, 1000, 100, 10)
        if on:
            io.record()

        def tick(n: int, io=io) -> None:
            rx_log, tx_log = io.rx_log, io.tx_log
            for k in range(n):
                io.drain(k)
                io.send(tx)
                if rx_log is not None:      # what log_frames does once the writer has them
                    rx_log.clear()
                    tx_log.clear()          # type: ignore[union-attr]
        rows.append((f"drain {a.rx} + send {a.tx}, recording {name}", _best(tick, a.n)))
    with tempfile.TemporaryDirectory() as d:
        w = ProcessLogWriter(Path(d) / "b.mcap", metadata={}, frames=[FrameBus("can0", "{}")])
        w.start()
        port = w.frame_port(0)
        txs = [(time.monotonic_ns(), m) for m in tx]

        def batch(n: int) -> None:
            for k in range(n):
                port.write(k, k * 1_000_000, rx, txs)
                if w._n_pending >= w.batch:     # the next tick's first record hands the batch over
                    w._flush()
        rows.append((f"log_frames: pack {a.rx + a.tx} frames + ProcFrames.write (+ pipe)", _best(batch, a.n)))
        rec = schema.TickRecord(0, 0, *([0.0] * 11), 0, 20_000, 0, 2)

        def record(n: int) -> None:         # for scale: what every tick pays already
            write = w.write
            for k in range(n):
                write(rec._replace(tick=k, t_ns=k * 1_000_000))
        rows.append(("for scale: one TickRecord through ProcessLogWriter.write", _best(record, a.n)))
        w.close()
    width = max(len(r) for r, _ in rows)
    for r, ns in rows:
        print(f"{r:<{width}}  {ns:8.0f} ns/tick")
    cost = (rows[1][1] - rows[0][1] + rows[3][1] - rows[2][1]) / 2
    print(f"{'recording in the step (on - off, mean of 2)':<{width}}  {cost:8.0f} ns/tick")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
