"""Which CAN bus each device of each axis sits on, and what that asks of every bus.

A bus is named by its python-can arguments: two axes whose ``can`` (or ``joint.can``) say the
same thing share one bus, one drain and one SYNC per tick. Checked before any bus is opened:
the cyclic traffic of every axis on a bus must fit its bitrate, and no two devices on one bus
may answer on the same CAN id (their frames could not be told apart).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

from bowdend.config import Config
from bowdend.errors import BowdendError, ConfigError
from bowdend.runtime import build

SIMULATED_INTERFACES = frozenset({"virtual", "udp_multicast"})   # no bitrate to exceed


def bus_key(args: dict) -> str:
    """The name of the bus these python-can arguments open (order of keys does not matter)."""
    return json.dumps(args, sort_keys=True, default=repr)


@dataclass
class BusSpec:
    key: str
    args: dict
    where: str                      # the config key that first names it ("can", "axes[1].joint.can")
    devices: list[tuple[str, str, Any]] = field(default_factory=list)   # (axis, role, adapter)

    @property
    def needs_sync(self) -> bool:
        return any(getattr(a, "needs_sync", False) for _, _, a in self.devices)

    @property
    def has_encoder(self) -> bool:
        return any(role == "joint" for _, role, _ in self.devices)


def motor_args(ax_cfg: Config) -> dict:
    return ax_cfg.can


def joint_args(ax_cfg: Config) -> dict:
    return ax_cfg.joint.can or ax_cfg.can


def plan(cfg: Config) -> list[BusSpec]:
    """The buses of ``cfg`` in the order they are first named (the top-level ``can`` first)."""
    specs: dict[str, BusSpec] = {}

    def spec(args: dict, where: str) -> BusSpec:
        return specs.setdefault(bus_key(args), BusSpec(bus_key(args), args, where))

    spec(cfg.can, "can")
    for i, ax in enumerate(cfg.axes):
        c = ax.cfg
        pre = f"axes[{i}]." if cfg.multi else ""
        m = spec(motor_args(c), f"{pre}can" if bus_key(c.can) != bus_key(cfg.can) else "can")
        m.devices.append((ax.name, "motor", _adapter(build.motor, c, f"{pre}motor")))
        t = _adapter(build.tension, c, f"{pre}tension")
        if t is not None:
            m.devices.append((ax.name, "tension", t))
        j = spec(joint_args(c), f"{pre}joint.can" if c.joint.can else m.where)
        j.devices.append((ax.name, "joint", _adapter(build.encoder, c, f"{pre}joint")))
    return [s for s in specs.values() if s.devices]


def adapters(specs: list[BusSpec]) -> dict[str, dict[str, Any]]:
    """Axis name -> role (``motor``, ``joint``, ``tension``) -> the adapter the plan built: the
    loop takes these, so each is built (and an ODrive ``flat_endpoints`` file read) once."""
    out: dict[str, dict[str, Any]] = {}
    for s in specs:
        for axis, role, adapter in s.devices:
            out.setdefault(axis, {})[role] = adapter
    return out


def _adapter(make: Any, cfg: Config, key: str) -> Any:
    """An axis's adapter, as the loop will build it; what its constructor refuses (a setting
    that contradicts another) is the operator's to fix: exit 2 naming the section."""
    try:
        return make(cfg)
    except ConfigError:
        raise
    except (BowdendError, ValueError) as exc:
        raise ConfigError(cfg.source, key, str(exc)) from None


def load(spec: BusSpec, cfg: Config) -> tuple[float, int]:
    """(share of the bus, frames per second) of the cyclic traffic of every axis on it."""
    dlcs: list[int] = []
    for _, _, adapter in spec.devices:
        dlcs += list(adapter.bus_frames_per_tick())
    if spec.needs_sync:
        dlcs.append(0)          # our SYNC
    bits = sum(build.frame_bits(d) for d in dlcs) * cfg.loop.rate_hz
    return bits / bitrate(spec, cfg), round(len(dlcs) * cfg.loop.rate_hz)


def bitrate(spec: BusSpec, cfg: Config) -> int:
    b = spec.args.get("bitrate")
    return int(b) if isinstance(b, (int, float)) and b > 0 else cfg.safety.bus_bitrate


def check(cfg: Config) -> list[BusSpec]:
    """ConfigError (exit 2) for a bus that is overfull or on which two devices share a CAN id."""
    specs = plan(cfg)
    for s in specs:
        owner: dict[int, str] = {}
        for axis, role, adapter in s.devices:
            who = f"axis {axis} {role}" if cfg.multi else role
            for i in sorted(adapter.rx_ids):
                other = owner.setdefault(i, who)
                if other != who:
                    raise ConfigError(cfg.source, s.where, f"{other} and {who} both answer on CAN id 0x{i:X} of "
                                      "this bus: give one another node_id or its own bus")
        if s.args.get("interface") in SIMULATED_INTERFACES:
            continue
        share, fps = load(s, cfg)
        if share > cfg.safety.max_bus_load:
            axes = sorted({a for a, _, _ in s.devices})
            on = f" ({', '.join(axes)} on {s.where})" if cfg.multi else ""
            raise ConfigError(cfg.source, "loop.rate_hz",
                              f"cyclic traffic of {fps} frames/s{on} needs {share:.0%} of a "
                              f"{bitrate(s, cfg)} bit/s bus, above safety.max_bus_load {cfg.safety.max_bus_load:.0%}")
    return specs
