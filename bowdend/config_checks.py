"""The config checks that one key's type and range cannot express: the protocol's own
settings of a motor/joint/tension section, the python-can interface names, and the
cross-key rules (limits, the mode's needs, the sim plant mapping). Run by
``config.parse`` after the sections are built, so each error still names the file and
the dotted key (exit 2 before the bus is touched).
"""

from __future__ import annotations

import dataclasses
import difflib
import ipaddress
from pathlib import Path
from typing import Any

from bowdend.config_build import build, short as _short
from bowdend.config_schema import EMBEDDED, Config
from bowdend.errors import BowdendError, ConfigError


def _protocol_settings(section: Any, table: dict[str, str], file: str, prefix: str, sim: bool = False) -> Any:
    """The section's protocol settings, built from its extra keys by the protocol's SETTINGS
    dataclass; ``sim``: the config runs the simulated rig, so the protocol needs a simulated
    node too. A plugin that cannot be used is a ConfigError naming it (exit 2)."""
    from bowdend.drivers import registry
    from bowdend.drivers.base import settings_of
    name = section.protocol
    adapter = plugin_class(table, name, file, f"{prefix}.protocol")
    plugin = name not in table
    if sim and plugin:      # every built-in protocol has its simulated node (test_plugin_registry checks)
        plugin_class(registry.SIM_OF[table.group], name, file, f"{prefix}.protocol", table)
    ids = getattr(adapter, "NODE_IDS", None)
    node_id = getattr(section, "node_id", None)
    if ids is not None and node_id is not None and not ids[0] <= node_id <= ids[1]:
        raise ConfigError(file, f"{prefix}.node_id",
                          f"{node_id} is outside the {name} node ids {ids[0]}..{ids[1]}")
    settings_cls = settings_of(adapter)
    known = [f.name for f in dataclasses.fields(section)
             if not f.metadata.get("internal") and not f.metadata.get("extra")] + \
        [f.name for f in dataclasses.fields(settings_cls)]
    for key in section.extra:
        if key not in {f.name for f in dataclasses.fields(settings_cls)}:
            close = difflib.get_close_matches(str(key), known, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ConfigError(file, f"{prefix}.{key}",
                              f"unknown key for protocol {name!r}{hint}")
    extra = dict(section.extra)
    base = Path(file).parent if file != EMBEDDED else Path.cwd()
    for key in getattr(settings_cls, "PATHS", ()):
        value = extra.get(key)
        if isinstance(value, str) and value and not Path(value).is_absolute():
            extra[key] = str(base / value)
    try:
        return build(settings_cls, extra, file, prefix)
    except ConfigError:
        raise
    except (BowdendError, ValueError, OSError) as exc:   # the protocol's own checks (files it reads)
        raise ConfigError(file, prefix, str(exc)) from None
    except Exception as exc:
        if not plugin:
            raise       # a bug of bowdend's own: its traceback is wanted
        raise ConfigError(file, prefix, f"{registry.origin(table, name)}: its settings "
                          f"{settings_cls.__name__} failed: {type(exc).__name__}: {exc}") from None


def plugin_class(table: Any, name: str, file: str, key: str, adapters: Any = None) -> Any:
    """registry.load as a ConfigError (the config's key ``key``) naming the plugin when it does
    not load or does not keep the contract, or listing the protocols there are when nobody
    provides ``name``. ``adapters``: ``table`` is the simulated nodes of these adapters."""
    from bowdend.drivers import registry
    try:
        return registry.load(table, name)
    except KeyError:
        if adapters is not None or table.group.startswith("bowdend.sim_"):
            what = registry.origin(adapters, name) if adapters is not None else repr(name)
            raise ConfigError(file, key, f"{what} brings no simulated node (entry point group {table.group}): "
                              "set sim.enabled false to run it on a real bus") from None
        raise ConfigError(file, key, f"{_short(name)} is not one of {', '.join(registry.names(table))} (a plugin's "
                          f"protocol needs its package installed: entry point group {table.group})") from None
    except registry.PluginError as exc:
        raise ConfigError(file, key, str(exc)) from None


def _cross_checks(cfg: Config, file: str, in_axes: bool = False) -> None:
    """``in_axes``: ``cfg`` is one axis of several (what holds for the loop is checked across them)."""
    for key, mapping in (("can", cfg.can), ("joint.can", cfg.joint.can)):
        if mapping is not None:
            _check_interface(mapping, file, key)
    for key in ("joint_limits", "motor_limits"):
        lim = getattr(cfg.safety, key)
        if lim is not None and (len(lim) != 2 or not lim[0] < lim[1]):
            raise ConfigError(file, f"safety.{key}", "must be [lo, hi] with lo < hi")
    if cfg.controller.mode == "hysteresis" and cfg.controller.hysteresis is None:
        raise ConfigError(file, "controller.hysteresis",
                          "mode hysteresis needs the model: paste what `bowdend identify --model hysteresis` prints")
    if cfg.controller.m_min >= cfg.controller.m_max:
        raise ConfigError(file, "controller.m_min", "must be below controller.m_max")
    if cfg.motor.rad_per_turn == 0.0:
        raise ConfigError(file, "motor.rad_per_turn", "must not be 0")
    if not cfg.controller.m_min <= cfg.controller.initial.m <= cfg.controller.m_max:
        raise ConfigError(file, "controller.initial.m", "must lie within [m_min, m_max]")
    if cfg.controller.tension_gain:
        if cfg.tension.protocol is None:
            raise ConfigError(file, "controller.tension_gain", "needs a tension sensor (tension.protocol)")
        if cfg.controller.mode not in ("none", "fixed", "direct", "adaptive"):
            raise ConfigError(file, "controller.tension_gain",
                              f"the tension feedforward is built into modes none, fixed, direct and adaptive, "
                              f"not {cfg.controller.mode!r}")
    if cfg.tension.newton_per_unit == 0.0:
        raise ConfigError(file, "tension.newton_per_unit", "must not be 0")
    _reference_checks(cfg, file, in_axes)
    if cfg.sim.plant:
        from bowdend.drivers.sim.plant import params_from_mapping
        try:
            params_from_mapping(cfg.sim.plant)
        except (ValueError, TypeError) as exc:
            raise ConfigError(file, "sim.plant", str(exc)) from None


def _reference_checks(cfg: Config, file: str, in_axes: bool = False) -> None:
    """What one key cannot say of the reference: a file needs its path, a stream that listens
    beyond loopback needs the senders it trusts (the wire has no authentication)."""
    r = cfg.reference
    if r.kind == "file" and not r.path:
        raise ConfigError(file, "reference.path", "required for reference.kind file: a CSV (t,position) or an MCAP log")
    if r.kind == "stream":
        try:
            host = ipaddress.ip_address(r.host)
        except ValueError:
            raise ConfigError(file, "reference.host", f"{_short(r.host)} is not an IP address") from None
        for i, a in enumerate(r.allow):
            try:
                ipaddress.ip_address(a)
            except ValueError:
                raise ConfigError(file, f"reference.allow[{i}]", f"{_short(a)} is not an IP address") from None
        if not host.is_loopback and not r.allow:
            raise ConfigError(file, "reference.allow", f"required when reference.host ({r.host}) is not loopback: "
                              "the sender addresses to accept (the setpoint wire has no authentication)")
    if cfg.live.accept_setpoints and r.kind != "stream" and not in_axes:
        raise ConfigError(file, "live.accept_setpoints", "needs reference.kind stream (Foxglove setpoints go "
                          "through the stream's bounds)")


def _check_interface(mapping: dict, file: str, key: str) -> None:
    """python-can's own list of interfaces (with plugins), so a typo is exit 2 at check-config."""
    from can.interfaces import VALID_INTERFACES
    name = mapping.get("interface")
    if not isinstance(name, str):
        raise ConfigError(file, f"{key}.interface",
                          "required: the python-can interface name (virtual, socketcan, ...)")
    if name not in VALID_INTERFACES:
        close = difflib.get_close_matches(name, sorted(VALID_INTERFACES), n=1)
        hint = (f" (did you mean {close[0]!r}?)" if close
                else f" (python-can knows: {', '.join(sorted(VALID_INTERFACES))})")
        raise ConfigError(file, f"{key}.interface", f"{_short(name)} is not a python-can interface{hint}")
    bad = next((k for k in mapping if not isinstance(k, str) or not k.isidentifier()), None)
    if bad is not None:
        raise ConfigError(file, f"{key}.{bad}", "not a python-can bus argument name")
