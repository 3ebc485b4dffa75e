"""Config objects → the runtime pieces (controller params, reference, adapters,
simulated rig). The only place that knows both the config tree and the
constructors, so neither side needs to know the other."""

from __future__ import annotations

import errno
import math
import os
from pathlib import Path
from typing import Any

import can

from bowdend.config import Config
from dataclasses import asdict

from bowdend.control import adaptive as ad
from bowdend.control import modes
from bowdend.control.feedback import FeedbackParams
from bowdend.control.hysteresis import HysteresisModel
from bowdend.control.lag import LagParams
from bowdend.control.backlash import Backlash
from bowdend.control.reference import Reference
from bowdend.control.setpoints import StreamParams
from bowdend.drivers import registry
from bowdend.drivers.sim import plant as plant_mod
from bowdend.drivers.base import JointEncoder, MotorDrive, SimTiming
from bowdend.drivers.sim.rig import SimRig
from bowdend.errors import BowdendError, BusError, ConfigError

LIMIT_MARGIN_RAD, LIMIT_MARGIN_SHARE = 0.05, 0.05   # a stream's target: inside joint_limits by this
EXTRAPOLATE_S = 0.02              # how long a stream's newest setpoint is extrapolated at most
KAPPA_TIMES_PEAK_VELOCITY = 90.0   # docs/control.md, Eqn 3: κ·θ̇_max ≈ 60–120


RESIDUAL_S = (-0.02, 0.05)   # docs/control.md, Eqn 17: the lag beyond the drive's, bounds (s)
LEAD_SHARE = 1 / 3    # docs/control.md, Eqn 16: a third of the crossing's hold before the reference turns


def preview_auto(cfg: Config) -> bool:
    return cfg.controller.preview_s == "auto"


def delay_ticks(cfg: Config) -> int:
    """D of docs/control.md, Eqn 7: the ticks between a command and the sample it shows in
    (preview_s auto: the start value of the estimate, the transport ticks)."""
    c = cfg.controller
    preview = 0.0 if preview_auto(cfg) else float(c.preview_s)
    return c.transport_ticks + round(preview * cfg.loop.rate_hz)


def lag_params(cfg: Config) -> LagParams | None:
    """The online estimate of the drive's lag (docs/control.md, Eqn 14) when preview_s is auto."""
    if not preview_auto(cfg):
        return None
    n = cfg.controller.transport_ticks
    return LagParams(period_s=cfg.period_s, transports=tuple(range(1, max(4, n + 2) + 1)), initial_transport=n)


def reference(cfg: Config, offset: float) -> Reference:
    r = cfg.reference
    return Reference(r.kind, r.amplitude, r.frequency, r.offset if r.offset is not None else offset, r.phase)


def peak_velocity(cfg: Config, trajectory: Any = None) -> float:
    """θ̇_max of the reference, what κ's default follows (control.md, Eqn 3): a formula's own,
    a file's (``trajectory``: the loaded file, else loaded here), a stream's bound."""
    r = cfg.reference
    if r.kind == "file":
        if trajectory is None:
            from bowdend.runtime import trajfile
            trajectory = trajfile.load(cfg)
        return float(trajectory.peak_velocity())
    if r.kind == "stream":
        return stream_max_velocity(cfg)
    return reference(cfg, 0.0).peak_velocity()


def stream_max_velocity(cfg: Config) -> float:
    return cfg.reference.max_velocity if cfg.reference.max_velocity is not None else cfg.controller.rate_limit


def stream_params(cfg: Config, preview_ticks: int, offset: float | None) -> StreamParams:
    r, lim = cfg.reference, cfg.safety.joint_limits
    rate = cfg.loop.rate_hz
    if lim:     # the target stays a margin inside: the joint's overshoot must not trip the limit fault
        margin = min(LIMIT_MARGIN_RAD, LIMIT_MARGIN_SHARE * (lim[1] - lim[0]))
        lim = (lim[0] + margin, lim[1] - margin)
    delay = preview_ticks if r.delay_s is None else round(r.delay_s * rate)
    return StreamParams(period_s=cfg.period_s, preview_ticks=preview_ticks, delay_ticks=delay,
                        timeout_ticks=max(1, round(r.timeout_s * rate)), max_velocity=stream_max_velocity(cfg),
                        max_acceleration=r.max_acceleration, lo=lim[0] if lim else -math.inf,
                        hi=lim[1] if lim else math.inf, offset=offset,
                        # a sender at 50 Hz or faster is bridged; beyond, the target stops and waits
                        extrapolate_ticks=max(preview_ticks, round(EXTRAPOLATE_S * rate)))


def controller_params(cfg: Config, peak: float | None = None) -> ad.ControllerParams:
    c = cfg.controller
    d = delay_ticks(cfg)
    lag = lag_params(cfg)
    # a delayed gradient needs γ·D ≲ 2 (with preview_s auto the step applies it to the estimated D)
    gamma = c.gamma if c.gamma is not None else (0.5 if lag is not None else min(0.5, 2.0 / d))
    sigma0 = c.sigma0 if c.sigma0 is not None else (1.0 - gamma) / 4.0
    initial = Backlash(c.initial.m, c.initial.c_r, c.initial.c_l).theta()
    m0 = c.M0 if c.M0 is not None else 2.0 * math.sqrt(sum(x * x for x in initial))
    vmax = peak if peak is not None else peak_velocity(cfg)
    kappa = c.kappa if c.kappa is not None else (KAPPA_TIMES_PEAK_VELOCITY / vmax if vmax > 0 else 1e3)
    return ad.ControllerParams(
        mode=ad.Mode(c.mode) if c.mode in modes.ADAPTIVE_FAMILY else ad.Mode.ADAPTIVE,
        kappa=kappa, gamma=gamma, gamma_m=c.gamma_m, sigma0=sigma0, m0_norm=m0,
        m_min=c.m_min, m_max=c.m_max, initial=initial, delay_ticks=d,
        max_step=c.rate_limit / cfg.loop.rate_hz,
        command_lo=cfg.safety.motor_limits[0] if cfg.safety.motor_limits else -math.inf,
        command_hi=cfg.safety.motor_limits[1] if cfg.safety.motor_limits else math.inf,
        tension_gain=c.tension_gain, period_s=cfg.period_s, lag=lag, lead_share=LEAD_SHARE,
        gamma_delay=2.0 if c.gamma is None else 0.0,
        lag_ticks=0.0 if lag is not None else float(c.preview_s) * cfg.loop.rate_hz,
        residual_lo=RESIDUAL_S[0] if lag is not None else 0.0, residual_hi=RESIDUAL_S[1] if lag is not None else 0.0)


def feedback_params(cfg: Config) -> FeedbackParams:
    f = cfg.controller.feedback
    return FeedbackParams(kp=f.kp, ki=f.ki, kd=f.kd, dt=cfg.period_s, limit=f.limit,
                          max_step=f.rate_limit / cfg.loop.rate_hz)


def controller(cfg: Config, peak_velocity: float | None = None) -> modes.Controller:
    """The configured mode as one Controller (pure step, initial state, logged estimates);
    ``peak_velocity``: the reference's θ̇_max when known (else found from the config)."""
    c = cfg.controller
    model = None
    if c.hysteresis is not None:
        h = c.hysteresis
        model = HysteresisModel(h.alpha_up, h.c_up, h.b_up, h.alpha_dn, h.c_dn, h.b_dn)
    try:
        return modes.make(c.mode, controller_params(cfg, peak_velocity), feedback_params(cfg), model,
                          asdict(c.bouc_wen))
    except ValueError as exc:   # a model the mode's own validity checks refuse
        raise ConfigError(cfg.source, f"controller ({c.mode})", str(exc)) from None


def _make(cfg: Config, table: registry.Table, name: str, key: str, *args: Any, **kwargs: Any) -> Any:
    """The protocol's class built with ``args``: a plugin's class that does not load, or whose
    constructor fails with anything but a BowdendError, is a ConfigError naming it (exit 2, no
    traceback); a built-in class's bug keeps its traceback."""
    from bowdend.config_checks import plugin_class
    cls = plugin_class(table, name, cfg.source, key)
    if name in table:
        return cls(*args, **kwargs)
    try:
        return cls(*args, **kwargs)
    except BowdendError:
        raise
    except Exception as exc:    # noqa: BLE001 - third-party constructors raise anything on bad input
        raise ConfigError(cfg.source, key, f"{registry.origin(table, name)}: {cls.__name__}(...) failed: "
                          f"{type(exc).__name__}: {exc}") from None


def motor(cfg: Config) -> MotorDrive:
    m = cfg.motor
    return _make(cfg, registry.MOTORS, m.protocol, "motor.protocol", m.node_id, m.rad_per_turn, m.settings,
                 period_s=cfg.period_s)


def encoder(cfg: Config) -> JointEncoder:
    j = cfg.joint
    return _make(cfg, registry.ENCODERS, j.protocol, "joint.protocol", j.node_id, j.counts_per_rev, j.sign,
                 j.offset_rad, j.settings, period_s=cfg.period_s)


def tension(cfg: Config):
    """The tension sensor adapter (drivers.registry.SENSORS or a plugin's), or None when none is configured."""
    t = cfg.tension
    if t.protocol is None:
        return None
    return _make(cfg, registry.SENSORS, t.protocol, "tension.protocol", t.newton_per_unit, t.offset_n, t.settings)


def frame_bits(dlc: int) -> int:
    """Worst-case bits of a CAN 2.0A data frame with bit stuffing (Davis et al., 2007)."""
    return 47 + 8 * dlc + (34 + 8 * dlc - 1) // 4




SIM_HINT = "`bowdend run` without -c runs the simulated rig"
# errno of "this interface is not there": no such device (socketcan bind), no CAN in the
# kernel at all (socket(PF_CAN) in a container), no such serial port.
_ABSENT = frozenset({errno.ENODEV, errno.ENXIO, errno.ENOENT, errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT})


def _short(value: object, limit: int = 200) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def open_bus(cfg: Config, can_args: dict | None = None, key: str | None = None) -> can.BusABC:
    """can.Bus(**can): any python-can interface works by configuration alone. An interface
    that is not there (or that python-can cannot use here) is the operator's to fix: a
    ConfigError (exit 2) naming the key, before any CAN traffic; any other failure to open
    is a BusError (exit 1)."""
    args = cfg.can if can_args is None else can_args
    if key is None:
        key = "can" if can_args is None or can_args is cfg.can else "joint.can"
    name, channel = args.get("interface"), args.get("channel")
    try:
        return can.Bus(**args)
    except can.CanInterfaceNotImplementedError as exc:
        raise ConfigError(cfg.source, f"{key}.interface",
                          f"python-can cannot use interface {_short(name)} here: {exc}; {SIM_HINT}") from None
    except OSError as exc:
        if exc.errno in _ABSENT or isinstance(exc.__cause__, OSError) and exc.__cause__.errno in _ABSENT:
            raise ConfigError(cfg.source, f"{key}.channel",
                              f"no CAN interface {channel} ({name}: {exc.strerror or exc}); {SIM_HINT}") from None
        raise BusError(f"cannot open CAN bus {_short(args)}: {exc}") from exc
    except TypeError as exc:      # an argument the interface does not take
        raise ConfigError(cfg.source, key, f"python-can {name} refused the arguments: {exc}") from None
    except Exception as exc:      # noqa: BLE001 - third-party constructors raise anything on bad input
        raise BusError(f"cannot open CAN bus {_short(args)}: {type(exc).__name__}: {exc}") from exc


def check_log_path(path: str | Path, key: str, source: str) -> None:
    """ConfigError (exit 2) unless the log file could be created at ``path``: ``path`` is
    not a directory, and its nearest existing folder takes a new file (the writer makes the
    missing folders later). Probed with an unnamed O_TMPFILE, which vanishes on close, so a
    refused or a checked run leaves no trace; where the file system has no O_TMPFILE
    (procfs, sysfs, some FUSE) with a hidden file created and removed at once."""
    p = Path(os.path.abspath(path))
    if p.is_dir():
        raise ConfigError(source, key, f"{p} is a directory, not a log file")
    if p.exists():
        if not os.access(p, os.W_OK):
            raise ConfigError(source, key, f"cannot write the log {p}: permission denied")
        return
    d = p.parent
    while not d.exists() and d != d.parent:
        d = d.parent
    if not d.is_dir():
        raise ConfigError(source, key, f"cannot create the log {p}: {d} is not a directory")
    try:
        _probe_dir(d)
    except OSError as exc:
        raise ConfigError(source, key, f"cannot create the log {p}: {d}: {exc.strerror or exc}") from None


def _probe_dir(d: Path) -> None:
    """Create a file in ``d`` that nobody sees, and drop it; OSError if ``d`` takes none."""
    tmpfile = getattr(os, "O_TMPFILE", 0)
    if tmpfile:
        try:
            os.close(os.open(d, tmpfile | os.O_WRONLY, 0o600))
            return
        except OSError as exc:
            if exc.errno not in (errno.EOPNOTSUPP, errno.EISDIR, errno.EINVAL):
                raise
    import tempfile
    fd, name = tempfile.mkstemp(dir=d, prefix=".bowdend-log-probe-")
    os.close(fd)
    os.unlink(name)


def sim_rig(cfg: Config, bus: can.BusABC, joint_bus: can.BusABC | None = None) -> SimRig:
    """The simulated nodes of the configured protocols, on ``bus``."""
    s, m, j = cfg.sim, cfg.motor, cfg.joint
    timing = SimTiming(s.motor_counts_per_turn, s.encoder_period_ms / 1e3, s.heartbeat_period_ms / 1e3)
    motor_node = _make(cfg, registry.SIM_MOTORS, m.protocol, "motor.protocol", m.node_id, m.rad_per_turn,
                       m.settings, timing)
    joint_node = _make(cfg, registry.SIM_ENCODERS, j.protocol, "joint.protocol", j.node_id, j.counts_per_rev,
                       j.sign, j.settings, timing)
    t = cfg.tension
    tension_node = None if t.protocol is None else \
        _make(cfg, registry.SIM_SENSORS, t.protocol, "tension.protocol", t.newton_per_unit, t.offset_n, t.settings)
    return SimRig(bus, cfg.period_s, plant_mod.params_from_mapping(s.plant), motor_node, joint_node,
                  joint_bus=joint_bus, tension=tension_node, tension_n_per_rad=s.tension_n_per_rad)
