"""Protocol name → adapter class: the built-in tables plus plugins found through entry points.

A built-in protocol is one module plus one line in a table below ("module:Class", the module
relative to this package, cf. python-can's BACKENDS). A third-party package adds its own without
touching bowdend by declaring an entry point in the table's group (``bowdend.motors``,
``bowdend.sim_motors``, ... see docs/plugins.md), as python-can finds third-party interfaces.

Classes are imported only when selected, so an unused protocol's optional dependency is never
needed and a broken plugin hurts only the config that selects it. Built-in names win: a plugin
cannot shadow ``odrive`` (its entry point is ignored). The metadata scan runs only for a name
that is not built in, so a config of built-in protocols never reads another package's metadata.
"""

from __future__ import annotations

import dataclasses
import importlib
from importlib import metadata
from typing import TYPE_CHECKING, Any

from .errors import BowdendError


class PluginError(BowdendError):
    """A plugin that cannot be used: its entry point does not load, or what it loads does not
    keep the contract of bowdend.drivers.base. Raised only when a config selects it."""


class Table(dict[str, str]):
    """The built-in protocols of one kind and the entry-point group where plugins add theirs.
    ``required``: the methods the loop (or the simulated rig) calls, checked on a plugin's class."""

    def __init__(self, group: str, contract: str, required: tuple[str, ...], builtin: dict[str, str]) -> None:
        super().__init__(builtin)
        self.group = group
        self.contract = contract
        self.required = required


_MOTOR_METHODS = ("on_frame", "fault", "state_text", "align", "start_frames", "enable_frames", "is_enabled",
                  "command_frames", "prepare_command", "prepared_frames", "poll_frames", "disable_frames",
                  "is_idle", "bus_frames_per_tick")
_ENCODER_METHODS = ("on_frame", "fault", "start_frames", "poll_frames", "bus_frames_per_tick")

MOTORS = Table("bowdend.motors", "MotorDrive", _MOTOR_METHODS, {
    "odrive": ".odrive.adapter:OdriveDrive",
    "cia402": ".cia402.adapter:Cia402Drive",
    "mit": ".mit:MitDrive",
    "dbc": ".dbc:DbcDrive",
})

ENCODERS = Table("bowdend.encoders", "JointEncoder", _ENCODER_METHODS, {
    "cia406": ".cia406:Cia406Encoder",
    "dbc": ".dbc:DbcEncoder",
})

# Sensors of one SI quantity (tension: the cable tension input, newtons): ``value``, ``samples``.
SENSORS = Table("bowdend.sensors", "sensor (see drivers.dbc.DbcSensor)", ("on_frame", "fault", "bus_frames_per_tick"), {
    "dbc": ".dbc:DbcSensor",
})

SIM_SENSORS = Table("bowdend.sim_sensors", "simulated sensor (see drivers.sim.dbc_node.SimDbcSensor)",
                    ("sample",), {
                        "dbc": ".sim.dbc_node:SimDbcSensor",
                    })

SIM_MOTORS = Table("bowdend.sim_motors", "SimMotorNode", ("handle", "command_rad", "sample", "boot_frames"), {
    "odrive": ".sim.nodes:SimOdrive",
    "cia402": ".sim.cia402_node:SimCia402",
    "mit": ".sim.mit_node:SimMit",
    "dbc": ".sim.dbc_node:SimDbcDrive",
})

SIM_ENCODERS = Table("bowdend.sim_encoders", "SimJointNode", ("handle", "sample", "boot_frames"), {
    "cia406": ".sim.nodes:SimCia406",
    "dbc": ".sim.dbc_node:SimDbcEncoder",
})

TABLES = (MOTORS, ENCODERS, SENSORS, SIM_MOTORS, SIM_ENCODERS, SIM_SENSORS)

# The simulated-node table of each adapter table (a plugin protocol brings its node in the sim group).
SIM_OF = {MOTORS.group: SIM_MOTORS, ENCODERS.group: SIM_ENCODERS, SENSORS.group: SIM_SENSORS}


def _entry_points(table: Table) -> dict[str, list[metadata.EntryPoint]]:
    """Every plugin of the group by name, built-in names left out (one distribution each: a
    package on sys.path twice is seen once, the first, as importlib.metadata does)."""
    found: dict[str, list[metadata.EntryPoint]] = {}
    for ep in metadata.entry_points(group=table.group):
        if ep.name not in table:
            found.setdefault(ep.name, []).append(ep)
    return found


def plugins(table: Table) -> dict[str, str]:
    """The plugin protocols of a table: name → where it comes from (for lists and messages)."""
    return {name: " or ".join(describe(ep) for ep in eps) for name, eps in sorted(_entry_points(table).items())}


def shadowed(table: Table) -> list[str]:
    """Entry points of the group that carry a built-in name, each described: they are ignored."""
    return [describe(ep) for ep in metadata.entry_points(group=table.group) if ep.name in table]


def names(table: Table) -> list[str]:
    """Every protocol a config may select: the built-in ones first, then the plugins'."""
    return [*table, *sorted(_entry_points(table))]


def origin(table: Table, name: str) -> str:
    """Where protocol ``name`` comes from, in words (built in, or which plugin)."""
    if name in table:
        return f"built-in protocol {name!r}"
    return plugins(table).get(name, f"protocol {name!r}")


def describe(ep: metadata.EntryPoint) -> str:
    dist = getattr(ep, "dist", None)
    by = f"{dist.name} {dist.version}" if dist is not None else "unknown distribution"
    return f"plugin {ep.name!r} ({by}, {ep.group} = {ep.value})"


def load(table: Table, name: str) -> Any:
    """The class a table or a plugin names; a plugin's class checked against the contract.
    KeyError for a name nobody provides; PluginError for a plugin that cannot be used."""
    if name in table:
        module, _, cls = table[name].partition(":")
        return getattr(importlib.import_module(module, __package__), cls)
    eps = _entry_points(table).get(name)
    if not eps:
        raise KeyError(name)
    if len(eps) > 1:
        raise PluginError(f"{name!r} is offered by {len(eps)} plugins: {'; '.join(describe(e) for e in eps)}: "
                          "uninstall all but one")
    ep = eps[0]
    try:
        obj = ep.load()
    except Exception as exc:    # noqa: BLE001 - third-party import code raises anything
        raise PluginError(f"{describe(ep)} does not load: {type(exc).__name__}: {exc}") from None
    check(table, obj, describe(ep))
    return obj


def check(table: Table, obj: Any, what: str) -> None:
    """PluginError unless ``obj`` is a class with the table's methods, a SETTINGS dataclass
    (if any) and a (lo, hi) NODE_IDS (if any): what the config layer and the loop rely on."""
    if not isinstance(obj, type):
        raise PluginError(f"{what} is not a class but {type(obj).__name__}")
    missing = [m for m in table.required if not callable(getattr(obj, m, None))]
    if missing:
        raise PluginError(f"{what}: {obj.__name__} lacks {', '.join(missing)} "
                          f"(the {table.contract} contract of bowdend.drivers.base)")
    settings = getattr(obj, "SETTINGS", None)
    if settings is not None and not (isinstance(settings, type) and dataclasses.is_dataclass(settings)):
        raise PluginError(f"{what}: {obj.__name__}.SETTINGS must be a dataclass, not {settings!r:.60}")
    ids = getattr(obj, "NODE_IDS", None)
    if ids is not None and not (isinstance(ids, tuple) and len(ids) == 2 and all(type(i) is int for i in ids)
                                and ids[0] <= ids[1]):
        raise PluginError(f"{what}: {obj.__name__}.NODE_IDS must be (lo, hi) integers, not {ids!r:.60}")


if TYPE_CHECKING:   # never runs: mypy checks every adapter against the contract in base.py
    from .base import JointEncoder, MotorDrive
    from .cia402.adapter import Cia402Drive
    from .cia406 import Cia406Encoder
    from .dbc import DbcDrive, DbcEncoder
    from .mit import MitDrive
    from .odrive.adapter import OdriveDrive

    _odrive: type[MotorDrive] = OdriveDrive
    _cia402: type[MotorDrive] = Cia402Drive
    _mit: type[MotorDrive] = MitDrive
    _dbc: type[MotorDrive] = DbcDrive
    _cia406: type[JointEncoder] = Cia406Encoder
    _dbc_encoder: type[JointEncoder] = DbcEncoder
