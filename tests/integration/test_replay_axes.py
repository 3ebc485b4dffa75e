"""`bowdend replay` / `identify` per axis (#19) on a two-axis log of the daemon against the
simulated rig: two cables on two buses with distinct plants, modes and references, so reading
one axis's channel or metadata for the other fails the numbers."""

from __future__ import annotations

import json
import math
import os
from itertools import count

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader

from bowdend import cli, config
from bowdend.analysis.verify import controller_from_metadata, metadata_of, verify
from bowdend.log import schema
from bowdend.log.load import load
from bowdend.log.schema import Phase

_ids = count()

TWO = """
can: {{interface: virtual, channel: {ch}-a}}
loop: {{priority: null, rate_hz: 250}}
safety: {{max_missed: 0.9}}    # 2 cores shared by many test runs: a late tick is no fault here
controller: {{mode: adaptive}}
sim: {{enabled: true}}
axes:
  - name: hip
    motor: {{protocol: odrive, node_id: 1}}
    joint: {{protocol: cia406, node_id: 5}}
    reference: {{kind: sine, amplitude: 0.2, frequency: 1.5}}
    sim: {{plant: {{kind: ideal, m: 1.0, c_r: 0.05, c_l: -0.05}}}}
  - name: knee
    motor: {{protocol: odrive, node_id: 2}}
    joint: {{protocol: cia406, node_id: 6, can: {{interface: virtual, channel: {ch}-b}}}}
    controller: {{mode: none}}
    reference: {{kind: triangle, amplitude: 0.3, frequency: 1.0}}
    sim: {{plant: {{kind: ideal, m: 0.8, c_r: 0.12, c_l: -0.02}}}}
"""
# (m, c_r - c_l) of each axis's plant, what identify must find
PLANTS = {"hip": (1.0, 0.10), "knee": (0.8, 0.14)}
MODES = {"hip": "adaptive", "knee": "none"}


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """(two-axis log, one-axis log, folder) from real runs of the daemon."""
    from bowdend.runtime import runner
    d = tmp_path_factory.mktemp("axes")
    mp = pytest.MonkeyPatch()
    try:
        ch = f"t19-{os.getpid()}-{next(_ids)}"
        cfg = config.parse(TWO.format(ch=ch), "two.yaml")
        result = runner.run(cfg, duration=3.0, log_path=d / "two.mcap")
        assert result.exit_code == 0, result.fault
        one = config.override(config.load(None), [f"can.channel={ch}-c", "loop.priority=null", "loop.rate_hz=250",
                                                  "safety.max_missed=0.9", "reference.frequency=2"])
        assert runner.run(one, duration=1.0, log_path=d / "one.mcap").exit_code == 0
    finally:
        mp.undo()
    return d / "two.mcap", d / "one.mcap", d


def _main(capsys, *argv: str) -> tuple[int, str, str]:
    code = cli.main(list(map(str, argv)))
    out, err = capsys.readouterr()
    return code, out, err


def _ticks_on(path, topic: str) -> dict[str, np.ndarray]:
    """The tick records of one channel decoded through mcap's own reader (not bowdend's chunk
    reader), as columns: what the per-axis numbers must be computed from."""
    with open(path, "rb") as f:
        recs = [schema.decode(m.data) for _, ch, m in make_reader(f).iter_messages(topics=[topic])]
    assert recs, topic
    return {name: np.array([getattr(r, name) for r in recs]) for name in ("tick", "error", "phase", "command")}


def _rmse(cols: dict[str, np.ndarray]) -> float:
    e = cols["error"][cols["phase"] == int(Phase.RUNNING)]
    return math.sqrt(float(np.mean(e * e)))


def test_log_has_the_per_axis_channels(logs):
    two, _, _ = logs
    with open(two, "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    assert {"/bowdend/hip/tick", "/bowdend/knee/tick"} <= topics
    assert "/bowdend/tick" not in topics


def test_replay_one_row_per_axis_with_its_own_numbers(logs, capsys):
    two, _, _ = logs
    code, out, _ = _main(capsys, "replay", two, "--json")
    assert code == 0
    doc = json.loads(out)
    assert [r["axis"] for r in doc["axes"]] == ["hip", "knee"]
    for r in doc["axes"]:
        cols = _ticks_on(two, f"/bowdend/{r['axis']}/tick")
        assert r["mode"] == MODES[r["axis"]]
        assert r["ticks"] == len(cols["tick"])
        assert r["rmse"] == pytest.approx(_rmse(cols), rel=1e-12)
    hip, knee = doc["axes"]
    assert knee["m"] == 1.0 and hip["m"] != 1.0       # mode none estimates nothing; adaptive does
    assert abs(hip["rmse"] - knee["rmse"]) > 1e-3      # a mix-up of the channels shows
    code, out, _ = _main(capsys, "replay", two)
    lines = out.splitlines()
    assert lines[0].split()[:3] == ["file", "axis", "mode"]
    assert [ln.split()[1:3] for ln in lines[1:3]] == [["hip", "adaptive"], ["knee", "none"]]
    assert f"{hip['rmse']:.3e}" in lines[1] and f"{knee['rmse']:.3e}" in lines[2]


def test_axis_option_reports_only_that_axis(logs, capsys):
    two, _, _ = logs
    knee = _ticks_on(two, "/bowdend/knee/tick")
    code, out, _ = _main(capsys, "replay", two, "--axis", "knee")
    assert code == 0
    assert "axis             knee\n" in out
    assert "mode none)" in out and "hip" not in out
    assert f"tracking RMSE    {_rmse(knee):.3e} rad" in out
    code, out, _ = _main(capsys, "replay", two, "--axis", "hip", "--json")
    assert [r["axis"] for r in json.loads(out)["axes"]] == ["hip"]


def test_unknown_axis_is_a_usage_error_naming_the_axes(logs, capsys):
    two, one, _ = logs
    for argv in (("replay", two, "--axis", "ankle"), ("replay", two, "--axis", "ankle", "--verify"),
                 ("replay", "--compare", two, "--axis", "ankle"), ("identify", two, "--axis", "ankle")):
        code, out, err = _main(capsys, *argv)
        assert code == 2, argv
        assert "no axis 'ankle'" in err and "hip, knee" in err and "Traceback" not in err
    code, _, err = _main(capsys, "replay", one, "--axis", "hip")
    assert code == 2 and "its axes: axis0" in err


def test_verify_per_axis_bit_for_bit(logs, capsys):
    two, _, _ = logs
    code, out, _ = _main(capsys, "replay", two, "--verify", "--json")
    assert code == 0
    by = {r["axis"]: r["verify"] for r in json.loads(out)["axes"]}
    for name in ("hip", "knee"):
        assert by[name]["ok"], by[name]
        assert by[name]["mode"] == MODES[name]
        assert by[name]["checked"] == int(np.sum(_ticks_on(two, f"/bowdend/{name}/tick")["phase"] == Phase.RUNNING))
    # each axis's own controller is what makes it verify: the other's does not
    hip, _ = load(two, axis="hip")
    knee, _ = load(two, axis="knee")
    assert not verify(knee, controller_from_metadata(metadata_of(hip))).ok
    code, out, _ = _main(capsys, "replay", two, "--verify", "--axis", "knee")
    assert code == 0 and "verify: OK" in out and "(none)" in out


def test_csv_per_axis_file_names(logs, capsys, tmp_path):
    two, _, _ = logs
    code, _, _ = _main(capsys, "replay", two, "--csv", tmp_path / "run.csv")
    assert code == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run-hip.csv", "run-knee.csv"]
    for name in ("hip", "knee"):
        cols = _ticks_on(two, f"/bowdend/{name}/tick")
        data = np.genfromtxt(tmp_path / f"run-{name}.csv", delimiter=",", names=True)
        assert np.array_equal(data["tick"].astype(np.int64), cols["tick"].astype(np.int64))
        assert np.array_equal(data["command"], cols["command"], equal_nan=True)
    code, _, _ = _main(capsys, "replay", two, "--axis", "knee", "--csv", tmp_path / "k.csv")
    assert code == 0 and (tmp_path / "k.csv").read_bytes() == (tmp_path / "run-knee.csv").read_bytes()


def test_plot_per_axis(logs, capsys, tmp_path):
    pytest.importorskip("matplotlib")
    two, _, _ = logs
    code, _, _ = _main(capsys, "replay", two, "--plot", tmp_path / "fig.svg")
    assert code == 0
    for name in ("hip", "knee"):
        assert f"two.mcap axis {name}" in (tmp_path / f"fig-{name}.svg").read_text()


def test_whatif_per_axis_takes_the_axis_config(logs, capsys):
    two, _, _ = logs
    code, out, _ = _main(capsys, "replay", two, "--set", "axis.hip.controller.gamma=0.05", "--plant", "sim",
                         "--json")
    assert code == 0
    w = {r["axis"]: r["whatif"] for r in json.loads(out)["axes"]}
    assert w["hip"]["plant_model"]["c_r"] == 0.05 and w["knee"]["plant_model"]["c_r"] == 0.12  # each its own rig
    assert w["hip"]["plant_model"]["m"] == 1.0 and w["knee"]["plant_model"]["m"] == 0.8
    assert w["hip"]["changed_params"]["gamma"][1] == 0.05
    assert "gamma" not in w["knee"]["changed_params"]
    # the model of the knee (mode none) with its own settings is close to what the knee logged
    assert w["knee"]["model_logged_settings"]["rmse"] == pytest.approx(w["knee"]["logged"]["rmse"], rel=0.2)
    code, out, _ = _main(capsys, "replay", two, "--set", "controller.gamma=0.05", "--plant", "sim")
    assert code == 0
    assert "two.mcap axis hip: what-if on plant 'sim'" in out and "two.mcap axis knee: what-if" in out


def test_compare_rows_per_axis(logs, capsys):
    two, one, _ = logs
    code, out, _ = _main(capsys, "replay", "--compare", two, one)
    assert code == 0
    lines = out.splitlines()
    assert lines[0].split()[:3] == ["log", "axis", "mode"]
    assert [ln.split()[:3] for ln in lines[1:4]] == [["two.mcap", "hip", "adaptive"], ["two.mcap", "knee", "none"],
                                                     ["one.mcap", "-", "adaptive"]]
    code, out, _ = _main(capsys, "replay", "--compare", two, "--axis", "knee", "--json")
    assert [(r["axis"], r["mode"]) for r in json.loads(out)["rows"]] == [("knee", "none")]


def test_folder_rows(logs, capsys):
    _, _, d = logs
    code, out, _ = _main(capsys, "replay", d)
    assert code == 0
    rows = [ln.split()[:3] for ln in out.splitlines()[1:4]]
    assert rows == [["one.mcap", "-", "adaptive"], ["two.mcap", "hip", "adaptive"], ["two.mcap", "knee", "none"]]


def test_identify_per_axis(logs, capsys):
    two, _, _ = logs
    code, out, _ = _main(capsys, "identify", two)
    assert code == 0
    doc = yaml.safe_load(out)
    assert [a["name"] for a in doc["axes"]] == ["hip", "knee"]
    for a in doc["axes"]:
        m, band = PLANTS[a["name"]]
        init = a["controller"]["initial"]
        assert init["m"] == pytest.approx(m, abs=0.03)
        assert init["c_r"] - init["c_l"] == pytest.approx(band, abs=0.02)
    code, out, _ = _main(capsys, "identify", two, "--axis", "knee", "--json")
    fits = json.loads(out)["axes"]
    assert [f["axis"] for f in fits] == ["knee"] and fits[0]["m"] == pytest.approx(0.8, abs=0.03)


def test_one_axis_log_prints_as_before(logs, capsys):
    _, one, _ = logs
    _, plain, _ = _main(capsys, "replay", one, "--verify")
    code, named, _ = _main(capsys, "replay", one, "--verify", "--axis", "axis0")
    assert code == 0 and named == plain
    assert "axis " not in plain and "verify: OK" in plain
    _, js, _ = _main(capsys, "replay", one, "--json")
    assert "axes" not in json.loads(js) and "axis" not in json.loads(js)
    _, ident, _ = _main(capsys, "identify", one)
    assert "axes:" not in ident and ident.splitlines()[-3] == "controller:"


# --- a streamed reference on one axis, a log rotated into parts ------------------------------
STREAMED = """
can: {{interface: virtual, channel: {ch}-a}}
loop: {{priority: null, rate_hz: 250}}
safety: {{max_missed: 0.9}}    # 2 cores shared by many test runs: a late tick is no fault here
log: {{rotate_s: 1.0}}
sim: {{enabled: true}}
axes:
  - name: hip
    motor: {{protocol: odrive, node_id: 1}}
    joint: {{protocol: cia406, node_id: 5}}
    controller: {{mode: fixed}}
    reference: {{kind: stream, port: {port}, offset: 0.0}}
  - name: knee
    motor: {{protocol: odrive, node_id: 2}}
    joint: {{protocol: cia406, node_id: 6, can: {{interface: virtual, channel: {ch}-b}}}}
    controller: {{mode: adaptive}}
"""


@pytest.fixture(scope="module")
def streamed(tmp_path_factory):
    """A run whose hip follows setpoints sent over UDP (loopback) and whose log rotates each
    second: run.mcap, run-0001.mcap, ... (the hip: main at 578d6c8 receives a stream for the
    first axis only, runtime/inputs.py)"""
    import threading
    import time

    from bowdend.runtime import runner
    from bowdend.stream.sender import SetpointSender
    from tests.support.net import free_udp_port
    d = tmp_path_factory.mktemp("streamed")
    port = free_udp_port()
    cfg = config.parse(STREAMED.format(ch=f"t19s-{os.getpid()}-{next(_ids)}", port=port), "streamed.yaml")
    stop = threading.Event()

    def send() -> None:
        with SetpointSender("127.0.0.1", port) as tx:
            t0 = time.monotonic()
            while not stop.is_set():
                tx.send(0.1 * math.sin(2 * math.pi * 0.8 * (time.monotonic() - t0)))
                time.sleep(0.002)

    sender = threading.Thread(target=send, daemon=True)
    mp = pytest.MonkeyPatch()
    try:
        sender.start()
        result = runner.run(cfg, duration=2.5, log_path=d / "run.mcap")
    finally:
        stop.set()
        sender.join()
        mp.undo()
    assert result.exit_code == 0, result.fault
    return d


def test_a_stream_on_one_axis_verifies_on_that_axis_only(streamed, capsys):
    code, out, _ = _main(capsys, "replay", streamed / "run.mcap", "--verify", "--json")
    assert code == 0
    by = {r["axis"]: r["verify"] for r in json.loads(out)["axes"]}
    assert by["hip"]["ok"] and by["knee"]["ok"], by
    assert "stream" not in by["knee"]                   # the hip's stream start is not the knee's
    assert by["hip"]["stream"]["setpoints"] > 50 and by["hip"]["stream"]["differing"] == 0


def test_a_rotated_part_continues_each_axis_own_state(streamed, capsys):
    parts = sorted(p.name for p in streamed.glob("*.mcap"))
    assert parts[:2] == ["run-0001.mcap", "run.mcap"] or parts[:2] == ["run-0001.mcap", "run-0002.mcap"]
    code, out, _ = _main(capsys, "replay", streamed / "run-0001.mcap", "--verify", "--json")
    assert code == 0
    by = {r["axis"]: r["verify"] for r in json.loads(out)["axes"]}
    for name, mode in (("hip", "fixed"), ("knee", "adaptive")):
        assert by[name]["ok"] and by[name]["continued_from"] == "run.mcap" and by[name]["mode"] == mode
    code, out, _ = _main(capsys, "replay", streamed, "--verify")
    assert code == 0
    assert out.count("ok (continued)") == 2 * (len(parts) - 1)
