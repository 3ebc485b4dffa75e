"""YAML → frozen, typed config objects, parsed once at start-up.

Every key is checked: unknown keys are errors with a "did you mean" hint, types
and ranges are enforced, and each error names the file and the dotted key, so
the CLI can exit 2 before it touches the bus. The loop never sees YAML or dicts
(the only mappings kept are the python-can bus arguments and the sim plant
mapping, both handed to code that validates them itself).

The sections are in :mod:`bowdend.config_schema` and the cross-key checks in
:mod:`bowdend.config_checks`; every name is importable from here as before.
"""

from __future__ import annotations

import dataclasses
from importlib import resources
from pathlib import Path
from typing import Any

from bowdend import yamlsafe
from bowdend.config_axes import OWN, SINGLE, AxisConfig, parse_axes
from bowdend.config_build import build
from bowdend.config_checks import _check_interface, _cross_checks, _protocol_settings  # noqa: F401
from bowdend.config_schema import (  # noqa: F401 - the sections, re-exported
    BoucWenConfig,
    Config,
    ControllerConfig,
    EMBEDDED,
    FeedbackConfig,
    HysteresisConfig,
    InitialEstimates,
    JointConfig,
    LiveConfig,
    LogConfig,
    LoopConfig,
    MotorConfig,
    ReferenceConfig,
    SafetyConfig,
    SimConfig,
    TensionConfig,
    _EXTRA,
    _INTERNAL,
    _check,
)
from bowdend.errors import ConfigError


def _read(text: str, source: str) -> Any:
    try:
        return yamlsafe.load(text)
    except yamlsafe.YamlInputError as exc:
        raise ConfigError(source, exc.key, exc.problem) from None


def parse(text: str, source: str) -> Config:
    try:
        return _parse(text, source)
    except RecursionError:      # bounded by yamlsafe.MAX_DEPTH; this is the last resort
        raise ConfigError(source, "", "nested too deeply") from None


def _parse(text: str, source: str) -> Config:
    data = _read(text, source)
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(source, "", "the top level must be a mapping")
    if "axes" not in data:
        cfg = _parse_one(data, source, text)
        return dataclasses.replace(cfg, axes=(AxisConfig(SINGLE, cfg),))
    axes = parse_axes(data, source, lambda mapping, own_text: _parse_one(mapping, source, own_text, True))
    _check_axes(axes, source)
    return dataclasses.replace(axes[0].cfg, text=text, axes=tuple(axes), multi=True)


def _check_axes(axes: list[AxisConfig], source: str) -> None:
    """What one axis alone cannot say: a stream port or a live view taken twice."""
    if axes[0].cfg.live.accept_setpoints and not any(ax.cfg.reference.kind == "stream" for ax in axes):
        raise ConfigError(source, "live.accept_setpoints", "needs an axis with reference.kind stream (Foxglove "
                          "setpoints go to that axis through the stream's bounds)")
    ports: dict[tuple[str, int], str] = {}
    for i, ax in enumerate(axes):
        r = ax.cfg.reference
        if r.kind == "stream":
            other = ports.setdefault((r.host, r.port), ax.name)
            if other != ax.name:
                raise ConfigError(source, f"axes[{i}].reference.port",
                                  f"{r.host}:{r.port} is axis {other}'s stream already: each axis needs its own port")


def _parse_one(data: dict, source: str, text: str, in_axes: bool = False) -> Config:
    """One axis's mapping (the one-axis form of a file) → its Config, every check run."""
    if "axes" in data:
        raise ConfigError(source, "axes", "an axis cannot hold axes")
    cfg = build(Config, data, source)
    from bowdend.drivers import registry
    sim = cfg.sim.enabled       # the protocols need their simulated nodes too (a plugin may bring none)
    motor = dataclasses.replace(cfg.motor,
                                settings=_protocol_settings(cfg.motor, registry.MOTORS, source, "motor", sim))
    joint = dataclasses.replace(cfg.joint,
                                settings=_protocol_settings(cfg.joint, registry.ENCODERS, source, "joint", sim))
    tension = cfg.tension
    if tension.protocol is not None:
        settings = _protocol_settings(tension, registry.SENSORS, source, "tension", sim)
        tension = dataclasses.replace(tension, settings=settings)
    elif tension.extra:
        key = next(iter(tension.extra))
        raise ConfigError(source, f"tension.{key}", "unknown key (set tension.protocol to use a tension sensor)")
    cfg = dataclasses.replace(cfg, motor=motor, joint=joint, tension=tension, source=source, text=text)
    _cross_checks(cfg, source, in_axes)
    return cfg


def embedded_text() -> str:
    return resources.files("bowdend.configs").joinpath("default.yaml").read_text(encoding="utf-8")


def load(path: str | Path | None) -> Config:
    """None: the embedded default (the simulated rig)."""
    if path is None:
        return parse(embedded_text(), EMBEDDED)
    p = Path(path)
    try:
        with open(p, "rb") as f:
            data = f.read(yamlsafe.MAX_BYTES + 1)   # bounded: a FIFO or /dev/zero is not a config
    except OSError as exc:
        raise ConfigError(str(p), "", f"cannot read: {exc.strerror or exc}") from None
    try:
        text = yamlsafe.decode(data)
    except yamlsafe.YamlInputError as exc:
        raise ConfigError(str(p), "", exc.problem) from None
    return parse(text, str(p))


# Path keys an override (``--set``) resolves against the working directory; in a file they
# are relative to the file's directory.
CWD_PATH_KEYS = frozenset({"reference.path"})


def _target(cfg: Config, data: dict, key: str) -> tuple[dict, list[str]]:
    """The mapping a ``--set`` key lands in and the key's parts within it: ``axis.NAME.…``
    is that axis's entry (``axis.axis0.…`` the top of a one-axis file)."""
    parts = key.split(".")
    names = [ax.name for ax in cfg.axes] or [SINGLE]
    if parts[0] == "axes" or parts[0].startswith("axes["):
        raise ConfigError("--set", key[:60], f"say axis.NAME.SECTION.KEY=VALUE to change one axis (NAME one of "
                          f"{', '.join(names)})")
    if parts[0] == "axis":
        if len(parts) < 3 or parts[1] not in names:
            raise ConfigError("--set", key[:60], f"expected axis.NAME.SECTION.KEY=VALUE with NAME one of "
                              f"{', '.join(names)}")
        if not cfg.multi:
            return data, parts[2:]
        entry = next(e for e in data["axes"] if isinstance(e, dict) and e.get("name") == parts[1])
        return entry, parts[2:]
    if cfg.multi and parts[0] in OWN:
        raise ConfigError("--set", key[:60], f"each axis has its own {parts[0]}: say axis.NAME.{key} "
                          f"(NAME one of {', '.join(names)})")
    return data, parts


def override(cfg: Config, assignments: list[str]) -> Config:
    """Apply ``section.key=value`` (value parsed as YAML, by the same hardened reader as a
    file) and re-validate everything."""
    data = _read(cfg.text, cfg.source) or {}
    for a in assignments:
        key, sep, raw = a.partition("=")
        if not sep:
            raise ConfigError("--set", key[:60], "override must look like section.key=value")
        node, parts = _target(cfg, data, key)
        inner = ".".join(parts)
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(cfg.source, key, f"{part} is not a mapping")
        try:
            value = yamlsafe.load(raw)
            if inner in CWD_PATH_KEYS and isinstance(value, str) and value and not Path(value).is_absolute():
                value = str(Path.cwd() / value)     # typed at a shell: relative to where it was typed
            node[parts[-1]] = value
        except yamlsafe.YamlInputError as exc:
            where = key if not exc.key else f"{key}{exc.key}" if exc.key.startswith("[") else f"{key}.{exc.key}"
            raise ConfigError("--set", where, exc.problem) from None
    return parse(yamlsafe.dump(data), cfg.source)
