"""The safe stop when the tick machinery itself failed (an exception escaped the tick):
hold the last command each guard let out, request every drive's stop every STOP_REPEAT_S
and wait for the confirmations, up to safety.stop_timeout. Never raises."""

from __future__ import annotations

from typing import Any, Callable


STOP_REPEAT_S = 0.02           # the safe stop repeats the drive's stop request this often


def emergency_stop(axes: list[Any], ios: list[Any], timeout_s: float, tick: int, period_ns: int,
                   clock: Callable[[], int], sleep: Callable[[float], None], log: Any) -> bool:
    """True once every drive confirmed it is idle."""
    end = clock() + round(timeout_s * 1e9)
    next_send = 0
    first = True
    idle = False
    while True:
        now = clock()
        try:
            for io in ios:
                io.drain(tick)
            idle = all(ax.motor.is_idle() for ax in axes)
            if (idle and not first) or now >= end:
                break
            if now >= next_send:
                for ax in axes:
                    frames = []
                    if first and ax.commanded and ax.out.last is not None:
                        frames += ax.motor.command_frames(ax.out.last)
                    for f in frames + ax.motor.disable_frames():
                        ax.motor_bus.send(f, timeout=0)
                first = False
                next_send = now + round(STOP_REPEAT_S * 1e9)
        except Exception as exc:  # noqa: BLE001 - we are already failing; report both, keep trying
            log.error("safe_stop_failed", error=repr(exc))
            first = False
            next_send = now + round(STOP_REPEAT_S * 1e9)
        sleep(period_ns / 1e9)
    for ax in axes:
        if ax.commanded and not ax.motor.is_idle():
            log.critical("drive_stop_unconfirmed", node=ax.motor_gate.name,
                         note="the drive did not confirm it stopped: it may still hold a position")
    return idle
