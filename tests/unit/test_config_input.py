"""Config input never crashes (#15): every bad file, `--set` or argument is exit 2 with a
one-line message naming the key or the byte/line position, never a traceback."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import os
import tempfile
import typing

import can
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bowdend import cli, config, yamlsafe
from bowdend.drivers import registry
from bowdend.errors import ConfigError


def main(*argv: str) -> tuple[int, str, str]:
    """cli.main in-process: (exit code, stdout, stderr). An exception fails the test."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(list(argv))
    return code, out.getvalue(), err.getvalue()


def check_file(tmp_path, data: bytes | str) -> tuple[int, str]:
    p = tmp_path / "rig.yaml"
    p.write_bytes(data.encode() if isinstance(data, str) else data)
    code, _out, err = main("check-config", str(p))
    assert "Traceback" not in err
    return code, err


LAUGHS = "\n".join([
    "can:",
    "  interface: virtual",
    '  a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]',
    "  b: &b [*a,*a,*a,*a,*a,*a,*a,*a,*a]",
    "  c: &c [*b,*b,*b,*b,*b,*b,*b,*b,*b]",
    "  d: &d [*c,*c,*c,*c,*c,*c,*c,*c,*c]",
    "  e: &e [*d,*d,*d,*d,*d,*d,*d,*d,*d]",
    "  f: &f [*e,*e,*e,*e,*e,*e,*e,*e,*e]",
    "  g: &g [*f,*f,*f,*f,*f,*f,*f,*f,*f]",
    "  h: &h [*g,*g,*g,*g,*g,*g,*g,*g,*g]",
    "  i: &i [*h,*h,*h,*h,*h,*h,*h,*h,*h]", ""])


@pytest.mark.parametrize("data, words", [
    (b"loop: {rate_hz: 1000}\n# \xff\xfe\n", ["not UTF-8", "byte 0xff", "byte offset 24", "line 2"]),
    ("a: " + "[" * 20000 + "]" * 20000 + "\n", ["nested deeper than 64", "line 1"]),
    ("loop: " + "{a: " * 20000 + "1" + "}" * 20000 + "\n", ["nested deeper than 64", "line 1"]),
    (LAUGHS, ["aliases (*a) are not allowed", "line 4"]),
    ("loop: {rate_hz: 1000}\nloop: {rate_hz: 500}\n", ["loop:", "duplicate key 'loop'", "line 2", "first on line 1"]),
    ("loop:\n  rate_hz: 1000\n  rate_hz: 500\n", ["loop.rate_hz:", "duplicate key", "line 3"]),
    ("loop: {rate_hz: " + "9" * 5000 + "}\n", ["loop.rate_hz:", "5000 digits", "out of range"]),
    ("loop: {cpus: [0, " + "9" * 30 + "]}\n", ["loop.cpus[1]:", "out of range"]),
    ("reference: {phase: !!timestamp x}\n", ["reference.phase:", "line 1"]),
    ("loop: {rate_hz: 1000}\n\x00\n", ["character #x0000", "line 2"]),
    ("loop: {rate_hz: [1000\n", ["not valid YAML at line 2"]),
])
def test_bad_files_exit_2_naming_the_key_or_position(tmp_path, data, words):
    code, err = check_file(tmp_path, data)
    assert code == 2, err
    assert err.count("\n") == 1, err             # one line
    for w in words:
        assert w in err, (w, err)


def test_billion_laughs_is_refused_before_run_builds_anything(tmp_path):
    p = tmp_path / "laughs.yaml"
    p.write_text(LAUGHS)
    code, _out, err = main("run", "-c", str(p), "--no-log", "--duration", "0.1")
    assert code == 2 and "aliases" in err and len(err) < 500


def test_a_file_too_big_or_endless_is_refused(tmp_path):
    code, err = check_file(tmp_path, b"# " + b"x" * yamlsafe.MAX_BYTES + b"\n")
    assert code == 2 and "larger than" in err
    code, _out, err = main("check-config", "/dev/zero")
    assert code == 2 and "/dev/zero" in err


def test_exponent_floats_are_numbers_and_other_scalars_unchanged(tmp_path):
    p = tmp_path / "rig.yaml"
    p.write_text("controller: {rate_limit: 1e1, feedback: {ki: +1e2}}\n"
                 "reference: {frequency: 1E-3, amplitude: .5e-1}\n"
                 "loop: {priority: 10, lock_memory: yes}\n"
                 "can: {interface: virtual, channel: '1e9'}\n")
    cfg = config.load(p)
    assert cfg.controller.rate_limit == 10.0 and cfg.controller.feedback.ki == 100.0
    assert cfg.reference.frequency == 0.001 and cfg.reference.amplitude == 0.05
    assert cfg.loop.priority == 10 and type(cfg.loop.priority) is int and cfg.loop.lock_memory is True
    assert cfg.can["channel"] == "1e9"
    # the string survives --set's round trip through YAML, the number too
    cfg = config.override(cfg, ["loop.rate_hz=2e3"])
    assert cfg.can["channel"] == "1e9" and cfg.loop.rate_hz == 2000.0
    assert yamlsafe.load("a: [1, 0x10, true, null, '1e3', 1.5, 1e3, 1_000, e3, 1e]") == \
        {"a": [1, 16, True, None, "1e3", 1.5, 1000.0, 1000, "e3", "1e"]}


@pytest.mark.parametrize("key, value, words", [
    ("can.interface", "socketcn", ["can.interface", "did you mean 'socketcan'"]),
    ("joint.can", "{interface: virtul, channel: x}", ["joint.can.interface", "did you mean 'virtual'"]),
    ("can.interface", "nosuchbus", ["can.interface", "not a python-can interface"]),
])
def test_interface_names_are_python_cans_own(key, value, words):
    code, _out, err = main("check-config", "--set", f"{key}={value}")
    assert code == 2 and "Traceback" not in err
    for w in words:
        assert w in err, err
    for name in can.interfaces.VALID_INTERFACES:      # every name python-can knows passes
        assert main("check-config", "--set", f"can.interface={name}", "--set", "can.channel=x")[0] == 0, name


NODE_TABLES = [("motor", registry.MOTORS), ("joint", registry.ENCODERS)]


@pytest.mark.parametrize("section, protocol", [(s, p) for s, t in NODE_TABLES for p in t])
def test_every_protocols_node_range_at_check_config(tmp_path, section, protocol):
    cls = registry.load(dict(NODE_TABLES)[section], protocol)
    ids = getattr(cls, "NODE_IDS", None)
    if ids is None:
        pytest.skip(f"{protocol} has no node id range (its ids come from its DBC)")
    base = ["--set", f"{section}.protocol={protocol}"]
    lo, hi = ids
    for bad in (lo - 1, hi + 1):
        code, _out, err = main("check-config", *base, "--set", f"{section}.node_id={bad}")
        if code == 2 and f"{section}.node_id" in err and f"{lo}..{hi}" not in err:
            continue            # below the key's own range (e.g. joint.node_id >= 1): also named
        assert code == 2 and f"{section}.node_id" in err and f"{lo}..{hi}" in err, err
    # the limits themselves are accepted as far as the node id goes
    for good in (lo, hi):
        code, _out, err = main("check-config", *base, "--set", f"{section}.node_id={good}")
        assert f"{section}.node_id" not in err, err


def test_odrive_node_100_names_the_key_and_the_range():
    code, _out, err = main("check-config", "--set", "motor.node_id=100")
    assert code == 2 and "motor.node_id" in err and "0..63" in err


@pytest.mark.parametrize("assignment, words", [
    ("loop.rate_hz=*a", ["--set", "loop.rate_hz", "alias"]),
    ("loop.rate_hz=" + "[" * 5000, ["--set", "loop.rate_hz", "nested deeper"]),
    ("loop.rate_hz=" + "7" * 5000, ["--set", "loop.rate_hz", "out of range"]),
    ("loop.rate_hz={a: 1, a: 2}", ["--set", "loop.rate_hz.a", "duplicate key"]),
    ("loop.rate_hz=\x07", ["--set", "loop.rate_hz", "#x0007"]),
    ("loop", ["--set", "section.key=value"]),
])
def test_set_goes_through_the_same_hardened_reader(assignment, words):
    code, _out, err = main("check-config", f"--set={assignment}")
    assert code == 2 and "Traceback" not in err and err.count("\n") == 1, err
    for w in words:
        assert w in err, (w, err)
    assert main("check-config", "--set", "loop.rate_hz=1e3")[0] == 0


@pytest.mark.parametrize("command", ["run", "sim"])
@pytest.mark.parametrize("value", ["0", "-1", "nan", "inf", "-inf"])
def test_duration_must_be_positive_and_finite(command, value):
    observer = can.Bus(interface="virtual", channel="duration-test")
    try:
        extra = ["--no-log"] if command == "run" else []
        code, _out, err = main(command, f"--duration={value}", *extra, "--set", "can.channel=duration-test")
        assert observer.recv(timeout=0.1) is None        # nothing was sent
    finally:
        observer.shutdown()
    assert code == 2 and "--duration" in err and "Traceback" not in err, err


# --- random input: exit 0 or 2, never an exception -------------------------------------------

def _dotted_keys(cls: type, prefix: str = "") -> list[str]:
    out = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.metadata.get("internal") or f.metadata.get("extra"):
            continue
        key = f"{prefix}{f.name}"
        out.append(key)
        tp = hints[f.name]
        inner = [a for a in typing.get_args(tp) if dataclasses.is_dataclass(a)] or [tp]
        if dataclasses.is_dataclass(inner[0]):
            out += _dotted_keys(inner[0], key + ".")
    return out


KEYS = _dotted_keys(config.Config) + ["can.interface", "can.channel", "can.bitrate", "motor.feedback",
                                     "motor.eds", "motor.dbc", "joint.dbc", "sim.plant.bend",
                                     "tension.protocol"]
LEAF_NAMES = sorted({k.rpartition(".")[2] for k in KEYS})
SCALARS = (st.none() | st.booleans() | st.integers(-(2**70), 2**70)
           | st.floats(allow_nan=True, allow_infinity=True)
           | st.sampled_from(["odrive", "cia402", "mit", "dbc", "cia406", "virtual", "socketcan", "adaptive",
                              "none", ".", "/", "/dev/null", "1e9", "0x10", "yes", "~", ""])
           | st.text(max_size=12))
VALUES = st.recursive(SCALARS, lambda kids: st.lists(kids, max_size=4)
                      | st.dictionaries(st.sampled_from(LEAF_NAMES) | st.text(max_size=6), kids, max_size=4),
                      max_leaves=12)
SECTION = st.sampled_from([f.name for f in dataclasses.fields(config.Config)
                           if not f.metadata.get("internal")])
DOCS = st.dictionaries(SECTION, st.dictionaries(st.sampled_from(LEAF_NAMES), VALUES, max_size=5) | VALUES,
                       max_size=5)

FAST = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _check_bytes(data: bytes) -> int:
    with tempfile.TemporaryDirectory() as d:
        p = os.path.join(d, "c.yaml")
        with open(p, "wb") as f:
            f.write(data)
        code, _out, err = main("check-config", p)
    assert code in (0, 2), err
    assert "Traceback" not in err
    return code


@FAST
@given(DOCS)
def test_random_yaml_documents_never_crash_check_config(doc):
    _check_bytes(yaml.safe_dump(doc, allow_unicode=True).encode())


@FAST
@given(DOCS, st.integers(0, 400), st.binary(min_size=1, max_size=8))
def test_random_bytes_in_yaml_never_crash_check_config(doc, at, junk):
    text = yaml.safe_dump(doc).encode()
    at = min(at, len(text))
    _check_bytes(text[:at] + junk + text[at:])


@FAST
@given(st.binary(max_size=300))
def test_random_bytes_never_crash_check_config(data):
    _check_bytes(data)


def _flow(value) -> str:
    return yaml.safe_dump(value, default_flow_style=True, width=10**6).strip().removesuffix("...").strip()


@FAST
@given(st.lists(st.tuples(st.sampled_from(KEYS) | st.text(max_size=10),
                          VALUES.map(_flow) | st.text(max_size=20)), min_size=1, max_size=3))
def test_random_set_never_crashes(pairs):
    argv = [f"--set={k}={v}" for k, v in pairs]
    code, _out, err = main("check-config", *argv)
    assert code in (0, 2) and "Traceback" not in err, err


def test_config_error_messages_stay_short(tmp_path):
    big = "x" * 100000
    p = tmp_path / "rig.yaml"
    p.write_text(f"controller: {{mode: {big}}}\nsim: {{enabled: [{big}]}}\n")
    with pytest.raises(ConfigError) as e:
        config.load(p)
    assert len(str(e.value)) < 300


@pytest.mark.parametrize("escape", ["\\U7fffffff", "\\Uffffffff", "\\UFFFFFFFFFFFFFFFFF"])
def test_an_escape_out_of_unicode_is_exit_2_not_a_traceback(tmp_path, escape):
    """Found by the hypothesis test: PyYAML's scanner calls chr() on a \\U escape unchecked."""
    code, err = check_file(tmp_path, f'can: {{interface: virtual, channel: "{escape}"}}\n')
    assert code == 2 and "escape sequence is out of range" in err and "Traceback" not in err
