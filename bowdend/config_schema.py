"""The typed sections of a bowdend config: frozen dataclasses whose field metadata
(``_check``: lo/hi/lo_open/choices) is what ``config_build.build`` enforces. Only the
shape and the per-key ranges live here; parsing and loading are in :mod:`bowdend.config`
(which re-exports every name here), the checks across keys in :mod:`bowdend.config_checks`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from bowdend.config_axes import AxisConfig

EMBEDDED = "<embedded default>"


def _check(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
           choices: tuple[str, ...] | None = None) -> dict[str, Any]:
    return {"lo": lo, "hi": hi, "lo_open": lo_open, "choices": choices}


@dataclass(frozen=True)
class LoopConfig:
    rate_hz: float = field(default=1000.0, metadata=_check(1.0, 20000.0))
    spin_us: float = field(default=200.0, metadata=_check(0.0, 5000.0))
    priority: int | None = field(default=None, metadata=_check(1, 99))   # SCHED_FIFO priority
    cpus: tuple[int, ...] | None = None                                   # CPU affinity
    lock_memory: bool = False                                             # mlockall
    gc_freeze: bool = True
    # auto: SYNC every tick when a device needs it (or the in-process sim runs); always: every
    # tick regardless (for `bowdend sim` in another process with protocols that do not use SYNC)
    sync: str = field(default="auto", metadata=_check(choices=("auto", "always")))
    # In the spin before each deadline: drain the bus and compute the controller step from
    # the feedback already there, so the deadline only sends (recomputed if a frame arrives).
    prepare: bool = True


# Keys of a motor/joint section that are not listed here belong to the selected
# protocol: they are validated against the adapter's SETTINGS dataclass (same
# metadata convention: lo/hi/lo_open/choices) and stored, typed, in ``settings``.
_EXTRA = {"extra": True}
_INTERNAL = {"internal": True}


@dataclass(frozen=True)
class MotorConfig:
    protocol: str = "odrive"
    node_id: int = field(default=1, metadata=_check(0, 127))
    rad_per_turn: float = 2.0 * math.pi   # joint rad per motor turn: gear ratio and sign
    enable_timeout_s: float = field(default=3.0, metadata=_check(0.0, 60.0, lo_open=True))
    align_to_joint: bool = True        # at start, shift the motor zero so motor reads the joint position
    # rad/s at the joint side: a motor sample further from the last accepted one than this
    # speed allows (plus two periods of jitter) is rejected as implausible and counted
    max_velocity: float = field(default=50.0, metadata=_check(0.0, 1e6, lo_open=True))
    extra: dict = field(default_factory=dict, metadata=_EXTRA)
    settings: Any = field(default=None, metadata=_INTERNAL)


@dataclass(frozen=True)
class JointConfig:
    protocol: str = "cia406"
    node_id: int = field(default=5, metadata=_check(1, 127))
    counts_per_rev: int = field(default=16384, metadata=_check(2, 2**31))
    sign: int = field(default=1, metadata=_check(choices=(1, -1)))
    offset_rad: float = 0.0
    can: dict | None = None            # the encoder on a bus of its own (can.Bus kwargs); null: the top-level can
    max_velocity: float = field(default=50.0, metadata=_check(0.0, 1e6, lo_open=True))   # rad/s, as motor's
    extra: dict = field(default_factory=dict, metadata=_EXTRA)
    settings: Any = field(default=None, metadata=_INTERNAL)


@dataclass(frozen=True)
class TensionConfig:
    """An optional cable-tension input (Jeong et al. feed a tension measurement forward):
    logged every tick on /bowdend/tension, and added to the command with
    controller.tension_gain. The sensor sits on the motor's bus."""
    protocol: str | None = None        # None: no sensor; "dbc": drivers.registry.SENSORS
    newton_per_unit: float = 1.0       # N per signal unit (cantools has applied the DBC's factor)
    offset_n: float = 0.0
    extra: dict = field(default_factory=dict, metadata=_EXTRA)
    settings: Any = field(default=None, metadata=_INTERNAL)


@dataclass(frozen=True)
class InitialEstimates:
    m: float = field(default=1.0, metadata=_check(0.0, None, lo_open=True))
    c_r: float = field(default=0.0, metadata=_check(0.0, None))
    c_l: float = field(default=0.0, metadata=_check(None, 0.0))


@dataclass(frozen=True)
class FeedbackConfig:
    """Joint PI(D) added to any mode's feedforward; all gains 0 (off) by default."""
    kp: float = field(default=0.0, metadata=_check(0.0, 100.0))
    ki: float = field(default=0.0, metadata=_check(0.0, 1e5))     # 1/s
    kd: float = field(default=0.0, metadata=_check(0.0, 10.0))    # s
    limit: float = field(default=0.2, metadata=_check(0.0, 10.0, lo_open=True))        # |correction|, rad
    rate_limit: float = field(default=10.0, metadata=_check(0.0, None, lo_open=True))  # rad/s


@dataclass(frozen=True)
class HysteresisConfig:
    """Su/Do backlash-like hysteresis model, as `bowdend identify --model hysteresis` prints it."""
    alpha_up: float = field(default=0.0, metadata=_check(0.0, None))
    c_up: float = field(default=0.0, metadata=_check(0.0, None))
    b_up: float = 0.0
    alpha_dn: float = field(default=0.0, metadata=_check(0.0, None))
    c_dn: float = field(default=0.0, metadata=_check(0.0, None))
    b_dn: float = 0.0


@dataclass(frozen=True)
class BoucWenConfig:
    """Shape of the normalised Bouc–Wen model (its gains κ_x, κ_w, δ adapt online)."""
    r: float = field(default=1.0, metadata=_check(0.0, 1.0, lo_open=True))
    sigma: float = field(default=0.5, metadata=_check(0.0, 0.5))
    n: float = field(default=8.0, metadata=_check(1.0, 64.0))
    gamma_x: float = field(default=1.0, metadata=_check(0.0, 10.0, lo_open=True))


@dataclass(frozen=True)
class ControllerConfig:
    mode: str = field(default="adaptive", metadata=_check(
        choices=("none", "fixed", "direct", "adaptive", "hysteresis", "bouc-wen")))
    feedback: FeedbackConfig = FeedbackConfig()
    hysteresis: HysteresisConfig | None = None
    bouc_wen: BoucWenConfig = BoucWenConfig()
    kappa: float | None = field(default=None, metadata=_check(0.0, None, lo_open=True))  # s/rad; None: 90/θ̇_max
    gamma: float | None = field(default=None, metadata=_check(0.0, 1.0, lo_open=True))   # None: min(0.5, 2/D)
    gamma_m: float = field(default=1.0, metadata=_check(0.0, 100.0, lo_open=True))
    sigma0: float | None = field(default=None, metadata=_check(0.0, 0.5))                # None: (1 − γ)/4
    M0: float | None = field(default=None, metadata=_check(0.0, None, lo_open=True))     # None: 2‖Θ̂(0)‖
    m_min: float = field(default=0.1, metadata=_check(0.0, None, lo_open=True))
    m_max: float = field(default=10.0, metadata=_check(0.0, None, lo_open=True))
    initial: InitialEstimates = InitialEstimates()
    # the drive's position-loop lag, s; auto: estimated online from the motor encoder
    preview_s: float | str = field(default="auto", metadata=_check(0.0, 1.0, choices=("auto",)))
    transport_ticks: int = field(default=2, metadata=_check(1, 100))   # command → measurement, in ticks
    rate_limit: float = field(default=10.0, metadata=_check(0.0, None, lo_open=True))  # rad/s at the joint
    tension_gain: float = field(default=0.0, metadata=_check(-1.0, 1.0))   # rad/N added to the command


@dataclass(frozen=True)
class ReferenceConfig:
    """θ_d(t): a built-in formula, a trajectory file, or setpoints streamed by another program
    (docs/reference.md)."""
    kind: str = field(default="sine", metadata=_check(choices=("sine", "triangle", "constant", "file", "stream")))
    amplitude: float = field(default=0.2, metadata=_check(0.0, 10.0))
    frequency: float = field(default=0.5, metadata=_check(0.0, 100.0))
    # rad added to the trajectory; None: the joint position when tracking starts (for a file
    # or a stream: minus its first point, so it starts where the joint is)
    offset: float | None = None
    phase: float = 0.0
    # kind file: a CSV (header t,position[,velocity]; s, rad, rad/s) or an MCAP log
    path: str | None = None
    topic: str = "/bowdend/tick"            # MCAP: the channel read (and ``field`` below: its field)
    repeat: bool = False                    # loop the file (a smooth seam joins its end to its start)
    time_scale: float = field(default=1.0, metadata=_check(0.01, 100.0))  # 2: the file's times doubled
    # repeat false: the last point is held this long, then the run ends (None: held until stopped)
    hold_s: float | None = field(default=1.0, metadata=_check(0.0, 1e7))
    # kind stream: UDP datagrams on host:port (docs/setpoints.md)
    host: str = "127.0.0.1"
    port: int = field(default=47000, metadata=_check(1, 65535))
    allow: tuple[str, ...] = ()             # sender addresses accepted when host is not loopback
    delay_s: float | None = field(default=None, metadata=_check(0.0, 1.0))   # None: the preview horizon
    timeout_s: float = field(default=0.1, metadata=_check(0.0, 60.0, lo_open=True))  # then hold
    # bounds of a streamed setpoint (and of the blend after a change): None = controller.rate_limit
    max_velocity: float | None = field(default=None, metadata=_check(0.0, 1e4, lo_open=True))
    max_acceleration: float = field(default=500.0, metadata=_check(0.0, 1e7, lo_open=True))   # rad/s²
    blend_s: float = field(default=0.5, metadata=_check(0.0, 60.0))   # a jump at a change fades in over this
    # Last: the key's name shadows dataclasses.field for the rest of the class body.
    field: str = "joint_position"           # MCAP: the field of ``topic`` that is the position


@dataclass(frozen=True)
class SafetyConfig:
    feedback_timeout: float = field(default=0.01, metadata=_check(0.0, 10.0, lo_open=True))  # s of executed ticks
    startup_timeout: float = field(default=3.0, metadata=_check(0.0, 60.0, lo_open=True))
    stop_timeout: float = field(default=0.5, metadata=_check(0.0, 60.0, lo_open=True))  # wait for the drive's IDLE
    joint_limits: tuple[float, ...] | None = None   # [lo, hi] rad: leaving it is a fault
    motor_limits: tuple[float, ...] | None = None   # [lo, hi] joint-side rad: commands are clamped into it
    can_error_limit: int = field(default=100, metadata=_check(0, 100000))   # error frames per second
    send_error_limit: int = field(default=10, metadata=_check(1, 100000))   # consecutive failed sends
    bus_bitrate: int = field(default=1_000_000, metadata=_check(10_000, 8_000_000))   # bit/s of the CAN bus
    max_bus_load: float = field(default=0.7, metadata=_check(0.0, 1.0, lo_open=True))  # share of bus_bitrate
    # Start-up takes the motor and joint positions only from this many consecutive samples
    # that agree (each within max_velocity of the one before).
    confirm_samples: int = field(default=5, metadata=_check(1, 1000))
    # Implausible samples (non-finite, or faster than max_velocity) of one device within 1 s
    # beyond this are a fault naming the node.
    max_rejected: int = field(default=10, metadata=_check(0, 100000))
    # Following error: |joint − reference| beyond max_error rad for max_error_s is a fault
    # (null: off). The default trips on a runaway, not on an uncompensated cable's dead band.
    max_error: float | None = field(default=0.75, metadata=_check(0.0, None, lo_open=True))
    max_error_s: float = field(default=0.02, metadata=_check(0.0, 10.0))
    # Missed deadlines: more than this share of the ticks of the last missed_window_s is a fault.
    max_missed: float = field(default=0.4, metadata=_check(0.0, 1.0, lo_open=True))
    missed_window_s: float = field(default=2.0, metadata=_check(0.1, 600.0))
    # Frames on any one id of a device, per loop tick averaged over 1 s, beyond this (plus
    # 50 frames/s) mean a second sender answers for the node: a fault naming the id. Above 2:
    # a frame received twice (a retransmission, an echoing interface) is not a second sender.
    max_id_rate: float = field(default=2.5, metadata=_check(0.0, 1000.0, lo_open=True))


@dataclass(frozen=True)
class SimConfig:
    enabled: bool = False
    plant: dict = field(default_factory=dict)      # validated by the plant's own parser
    motor_counts_per_turn: int = field(default=16384, metadata=_check(2, 2**31))
    encoder_period_ms: float = field(default=1.0, metadata=_check(0.0, 1000.0, lo_open=True))
    heartbeat_period_ms: float = field(default=100.0, metadata=_check(1.0, 10000.0))
    # inline: the in-process rig is stepped by the loop thread after each tick's record
    # (no second thread contending for the GIL mid-tick); thread: on a thread of its own,
    # replying whenever it is scheduled, like a device on a real bus.
    schedule: str = field(default="inline", metadata=_check(choices=("inline", "thread")))
    # The simulated tension sensor reads this stiffness times the cable's play from the
    # middle of its gap (a stand-in for a load cell, not a cable mechanics model).
    tension_n_per_rad: float = field(default=500.0, metadata=_check(0.0, 1e6))


@dataclass(frozen=True)
class LogConfig:
    path: str | None = "logs/bowdend-{time}.mcap"   # None: no log
    # 32 KiB: a chunk flush (zstd) holds the writer ~0.15 ms, not ~2 ms (bench results s7-chunks); +1 % on disk
    chunk_kib: int = field(default=32, metadata=_check(1, 65536))    # chunks close at max_loss_s / 2 anyway
    compression: str = field(default="zstd", metadata=_check(choices=("zstd", "lz4", "none")))
    # A failed log write (disk full, I/O error) never blocks the loop. stop: safe stop with a
    # fault (an experiment without its log is lost); continue: keep controlling, report it.
    on_error: str = field(default="stop", metadata=_check(choices=("stop", "continue")))
    max_loss_s: float = field(default=1.0, metadata=_check(0.05, 60.0))   # bound on ticks lost to a crash
    rotate_mb: float = field(default=0.0, metadata=_check(0.0, 1e6))      # 0: no size rotation
    rotate_s: float = field(default=0.0, metadata=_check(0.0, 1e7))       # 0: no time rotation
    keep_mb: float = field(default=0.0, metadata=_check(0.0, 1e9))        # 0: keep every log
    # process: the MCAP writer runs in a child process (its Python work off the loop's GIL,
    # and it finishes the file if the daemon is killed); thread: in this process.
    writer: str = field(default="process", metadata=_check(choices=("process", "thread")))
    # yield: the writer process keeps the daemon's scheduling and CPU share but asks for long
    # turns (a 20 ms EEVDF slice), so the loop waking up preempts a chunk flush at once (a loop
    # without real-time priority is not delayed by it) and it keeps up on a saturated machine
    # (a SIGKILL loses < 16 ticks); a kernel before 6.12 has no such slices: then as normal.
    # normal: scheduled as the daemon (a SCHED_FIFO loop preempts it; without real-time priority
    # a chunk flush may delay a tick by ms). idle: SCHED_IDLE, so a chunk flush never delays the
    # loop, but on a saturated machine it falls behind and a SIGKILL then loses what the daemon held.
    writer_sched: str = field(default="yield", metadata=_check(choices=("yield", "normal", "idle")))
    # Every raw CAN frame the loop sends and receives, on /bowdend/can/<bus>/tx and /rx
    # (can_msgs/msg/Frame; bowdend replay LOG --candump FILE exports them).
    frames: bool = False


@dataclass(frozen=True)
class LiveConfig:
    """Live view for Foxglove (bowdend.live.sink): off by default; loopback unless asked otherwise,
    because the WebSocket protocol has no authentication."""
    enabled: bool = False
    host: str = "127.0.0.1"
    port: int = field(default=8765, metadata=_check(0, 65535))            # 0: any free port
    rate_hz: float = field(default=100.0, metadata=_check(0.0, 1000.0, lo_open=True))
    # accept Foxglove client publishing on /bowdend/setpoint (reference.kind stream only)
    accept_setpoints: bool = False


@dataclass(frozen=True)
class Config:
    can: dict = field(default_factory=lambda: {"interface": "virtual", "channel": "bowden"})
    loop: LoopConfig = LoopConfig()
    motor: MotorConfig = MotorConfig()
    joint: JointConfig = JointConfig()
    tension: TensionConfig = TensionConfig()
    controller: ControllerConfig = ControllerConfig()
    reference: ReferenceConfig = ReferenceConfig()
    safety: SafetyConfig = SafetyConfig()
    sim: SimConfig = SimConfig()
    log: LogConfig = LogConfig()
    live: LiveConfig = LiveConfig()
    source: str = field(default=EMBEDDED, metadata=_INTERNAL)  # where it was read from
    text: str = field(default="", metadata=_INTERNAL)          # the YAML as read, for the log
    # The cables, each a one-axis Config (bowdend.config_axes); multi: the file used ``axes:``
    # (its log channels are then /bowdend/<name>/…; the one-axis form keeps /bowdend/tick).
    axes: tuple[AxisConfig, ...] = field(default=(), metadata=_INTERNAL)
    multi: bool = field(default=False, metadata=_INTERNAL)

    @property
    def period_s(self) -> float:
        return 1.0 / self.loop.rate_hz
