"""The per-axis analysis (#19) on hand-written logs of two axes: which events belong to an
axis, the per-axis output names, the rows and the identify YAML, and --verify applying a
run-time change of one axis's controller to that axis only."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bowdend import cli, config
from bowdend.analysis import axes
from bowdend.analysis.identify import axes_yaml
from bowdend.analysis.replay import format_rows
from bowdend.analysis.verify import verify
from bowdend.errors import UsageError
from bowdend.log.load import load
from bowdend.log.metadata import AXIS_KEYS
from bowdend.log.schema import AxisChannels, EventRecord
from bowdend.log.writer import write_log
from bowdend.runtime import build
from bowdend.runtime.result import controller_detail

from tests.unit.test_replay import synthetic_run


def _event(tick: int, detail: dict | None) -> EventRecord:
    return EventRecord(tick, tick * 10**6, "controller.mode", None, None, detail)


def test_events_of_an_axis_are_its_own_and_the_loops():
    evs = [_event(1, {"axis": "hip"}), _event(2, {"axis": "knee"}), _event(3, None), _event(4, {"x": 1})]
    assert [e.tick for e in axes.events_for(evs, "hip")] == [1, 3, 4]
    assert [e.tick for e in axes.events_for(evs, "knee")] == [2, 3, 4]
    assert [e.tick for e in axes.events_for(evs, None)] == [1, 2, 3, 4]     # a one-axis log: all


def test_output_path_names_the_axis_only_when_several_are_written():
    assert axes.output_path("out/run.csv", "hip", True) == Path("out/run-hip.csv")
    assert axes.output_path("fig.svg", "knee-2", True) == Path("fig-knee-2.svg")
    assert axes.output_path("out/run.csv", "hip", False) == Path("out/run.csv")


def test_axes_yaml_is_the_axes_list_of_a_config():
    text = axes_yaml([("hip", "# fit of hip\ncontroller:\n  initial: {m: 1.0, c_r: 0.05, c_l: -0.05}"),
                      ("knee", "controller:\n  preview_s: 0.002")])
    assert text.splitlines()[:3] == ["axes:", "  - name: hip", "    # fit of hip"]
    import yaml
    assert yaml.safe_load(text) == {"axes": [{"name": "hip", "controller": {"initial": {"m": 1.0, "c_r": 0.05,
                                                                                       "c_l": -0.05}}},
                                             {"name": "knee", "controller": {"preview_s": 0.002}}]}


def test_rows_get_the_axis_and_mode_columns_only_with_axes():
    base = {"file": "/x/a.mcap", "duration_s": 1.0, "ticks": 10, "missed_deadlines": 0, "rmse": 1e-3,
            "rmse_last_half": 1e-3, "peak": 2e-3, "m": 1.0, "c_r": 0.05, "c_l": -0.05, "step_ns_p99": 5000.0,
            "fault_ticks": 0, "damaged": False, "truncated": False, "mode": "adaptive"}
    plain = format_rows([base])
    assert plain.split("\n")[0].split()[:2] == ["file", "dur"]
    mixed = format_rows([base, {**base, "file": "/x/b.mcap", "axis": "knee", "mode": "none"}]).split("\n")
    assert mixed[0].split()[:4] == ["file", "axis", "mode", "dur"]
    assert mixed[1].split()[:3] == ["a.mcap", "-", "adaptive"]
    assert mixed[2].split()[:3] == ["b.mcap", "knee", "none"]


# --- a two-axis log written by hand --------------------------------------------------------

def _two_axis_log(path: Path, events: list[EventRecord] = ()) -> Path:
    """hip: the adaptive controller, knee: a stale joint sample every 40 ticks (two different
    runs), as the daemon logs two axes: the main record with ``axes``, each axis's controller
    keys in its own record, the ticks interleaved."""
    hip, hip_meta = synthetic_run("adaptive", ticks=800)
    knee, knee_meta = synthetic_run("adaptive", ticks=800, stale_every=40)
    main = {k: v for k, v in hip_meta.items() if k not in AXIS_KEYS}
    main["axes"] = json.dumps(["hip", "knee"])
    items: list = []
    for h, k in zip(hip, knee):
        items += [(0, h), (1, k)]
    items += list(events)
    write_log(path, items, metadata=main, axes=[AxisChannels("hip"), AxisChannels("knee")], multi=True,
              axis_metadata={"hip": {k: v for k, v in hip_meta.items() if k in AXIS_KEYS},
                             "knee": {k: v for k, v in knee_meta.items() if k in AXIS_KEYS}})
    return path


def test_each_axis_verifies_and_a_change_of_one_applies_to_it_only(tmp_path):
    plain = _two_axis_log(tmp_path / "two.mcap")
    for name in ("hip", "knee"):
        table, _ = load(plain, axis=name)
        assert axes.is_multi(table) and axes.axis_of(table) == name
        assert verify(table).ok
    none = build.controller_params(config.override(config.load(None), ["controller.mode=none"]))
    changed = _two_axis_log(tmp_path / "changed.mcap", [_event(400, {"axis": "knee", **controller_detail(none)})])
    hip, _ = load(changed, axis="hip")
    knee, _ = load(changed, axis="knee")
    assert verify(hip).ok                          # the knee's change is not the hip's
    v = verify(knee)
    assert not v.ok and v.mismatch.tick >= 400    # re-run as mode none from tick 400 on: it differs there
    assert "1 controller change(s)" in " ".join(v.notes)


def test_cli_on_a_hand_written_log(tmp_path, capsys):
    path = _two_axis_log(tmp_path / "two.mcap")
    assert cli.main(["replay", str(path), "--verify"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [ln.split()[1] for ln in lines[1:3]] == ["hip", "knee"] and all(ln.endswith("ok") for ln in lines[1:3])
    assert cli.main(["replay", str(path), "--axis", "Hip"]) == 2        # names are case-sensitive
    assert "its axes: hip, knee" in capsys.readouterr().err
    with pytest.raises(UsageError, match="no axis 'ankle'"):
        axes.names(path, "ankle")
    assert axes.names(path, None) == ["hip", "knee"] and axes.names(path, "knee") == ["knee"]
