"""The replay figure, laid out like the paper's Fig. 5 and Fig. 6 (matplotlib, Agg).

Left column, against time since tracking started: (a) reference θ_d and joint θ,
(b) tracking error e = θ − θ_d, (c) motor command v and measured motor position θ_m.
Right column: (d) slope estimate m̂, (e) crossing estimates ĉ_r and ĉ_l, (f) the cable's
input–output loop, joint θ against motor θ_m (the backlash hysteresis), coloured by time.
A what-if run (``bowdend replay --set/--plant``) is drawn over the logged one, dashed.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from bowdend.extras import check as _check
from bowdend.extras import require
from bowdend.log.schema import Phase
from bowdend.analysis.axes import is_multi
from bowdend.analysis.verify import metadata_of, mode_label, period_s

MAX_POINTS = 20_000     # per line; longer runs are decimated (min/max envelope for the error)
NEEDS = ("matplotlib", "analysis", "replay --plot")     # module, extra, what (bowdend.extras)


def check() -> None:
    """A UsageError naming ``bowdend[analysis]`` if matplotlib is missing: for a command to
    call before it reads a log, so the missing extra is said first, not after the analysis."""
    _check(*NEEDS)


def _mpl() -> Any:
    matplotlib = require(*NEEDS)
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _running(table: Any) -> tuple[np.ndarray, np.ndarray]:
    """Rows of the RUNNING phase (all rows if there are none) and their time in s."""
    rows = np.flatnonzero(table["phase"] == Phase.RUNNING)
    if not len(rows):
        rows = np.arange(len(table))
    tick = table["tick"][rows].astype(np.int64)
    t = (tick - tick[0]).astype(np.float64) * period_s(table) if len(rows) else np.zeros(0)
    return rows, t


def _decimate(n: int) -> np.ndarray:
    return np.arange(0, n, max(1, math.ceil(n / MAX_POINTS)))


def _envelope(ax: Any, t: np.ndarray, y: np.ndarray, **kw: Any) -> None:
    """A line for short series; the min/max band per bucket for long ones (keeps the peaks)."""
    n = len(y)
    if n <= MAX_POINTS:
        ax.plot(t, y, **kw)
        return
    b = math.ceil(n / (MAX_POINTS // 2))
    m = n // b * b
    lo, hi = y[:m].reshape(-1, b).min(axis=1), y[:m].reshape(-1, b).max(axis=1)
    tt = t[:m:b]
    label = kw.pop("label", None)
    ax.fill_between(tt, lo, hi, linewidth=0, alpha=0.8, label=label, **{k: v for k, v in kw.items() if k == "color"})


def _title(table: Any) -> str:
    meta = metadata_of(table)
    name = Path(table.path).name if getattr(table, "path", "") else "log"
    if is_multi(table):
        name += f" axis {table.axis}"
    return f"{name} - bowdend {meta.get('version', '?')}, controller mode {mode_label(meta)}"


def figure(table: Any, whatif: Any = None) -> Any:
    """The figure for a log (and optionally a what-if run over it); returns the Figure."""
    plt = _mpl()
    rows, t = _running(table)
    col = {k: table[k][rows] for k in ("reference", "joint_position", "error", "command", "motor_position",
                                       "m", "c_r", "c_l")}
    fig, axes = plt.subplots(3, 2, figsize=(15, 10.5), gridspec_kw={"width_ratios": [1.6, 1.0]})
    (a, d), (b, e), (c, f) = axes
    sel = _decimate(len(t))
    after = None
    if whatif is not None:
        arows, at = _running(whatif.table)
        after = ({k: whatif.table[k][arows] for k in col}, at, _decimate(len(at)), whatif.label)

    rmse = float(np.sqrt(np.mean(col["error"] ** 2))) if len(rows) else math.nan
    a.plot(t[sel], col["reference"][sel], color="0.2", lw=1.0, ls="--", label="reference θ_d")
    a.plot(t[sel], col["joint_position"][sel], color="tab:blue", lw=1.2, label="joint θ (logged)")
    _envelope(b, t, col["error"] * 1e3, color="tab:red", lw=0.8, label=f"logged, RMSE {rmse:.2e} rad")
    c.plot(t[sel], col["motor_position"][sel], color="tab:orange", lw=2.0, label="motor θ_m (logged)")
    c.plot(t[sel], col["command"][sel], color="tab:purple", lw=0.8, label="command v (logged)")
    d.plot(t[sel], col["m"][sel], color="tab:green", lw=1.2, label="m̂ (logged)")
    e.plot(t[sel], col["c_r"][sel], color="tab:red", lw=1.2, label="ĉ_r (logged)")
    e.plot(t[sel], col["c_l"][sel], color="tab:blue", lw=1.2, label="ĉ_l (logged)")
    sc = f.scatter(col["motor_position"][sel], col["joint_position"][sel], c=t[sel], s=2, cmap="viridis",
                   label="logged (colour: time)", rasterized=True)
    fig.colorbar(sc, ax=f, label="time since tracking started [s]", pad=0.01)

    if after is not None:
        ac, at, asel, label = after
        armse = float(np.sqrt(np.mean(ac["error"] ** 2))) if len(at) else math.nan
        a.plot(at[asel], ac["joint_position"][asel], color="tab:cyan", lw=1.0, ls="--", label=f"joint θ ({label})")
        _envelope(b, at, ac["error"] * 1e3, color="tab:gray", lw=0.8, ls="--", label=f"{label}, RMSE {armse:.2e} rad")
        c.plot(at[asel], ac["command"][asel], color="tab:pink", lw=1.0, ls="--", label=f"command v ({label})")
        d.plot(at[asel], ac["m"][asel], color="tab:olive", lw=1.0, ls="--", label=f"m̂ ({label})")
        e.plot(at[asel], ac["c_r"][asel], color="salmon", lw=1.0, ls="--", label=f"ĉ_r ({label})")
        e.plot(at[asel], ac["c_l"][asel], color="lightskyblue", lw=1.0, ls="--", label=f"ĉ_l ({label})")
        f.plot(ac["motor_position"][asel], ac["joint_position"][asel], color="0.4", lw=0.6, ls="--",
               label=label)

    a.set(title="(a) Tracking: reference and joint position", ylabel="position [rad]")
    b.set(title="(b) Tracking error e = θ − θ_d", ylabel="error [mrad]")
    b.axhline(0.0, color="0.5", lw=0.5)
    c.set(title="(c) Motor: command v and measured motor position θ_m", ylabel="position [rad]",
          xlabel="time since tracking started [s]")
    d.set(title="(d) Slope estimate m̂", ylabel="m̂ [-]")
    e.set(title="(e) Crossing estimates ĉ_r, ĉ_l", ylabel="[rad]")
    e.axhline(0.0, color="0.5", lw=0.5)
    f.set(title="(f) Input–output loop: joint vs motor (backlash hysteresis)", xlabel="motor θ_m [rad]",
          ylabel="joint θ [rad]")
    for ax, loc in ((a, "upper right"), (b, "upper right"), (c, "upper right"), (d, "best"), (e, "best")):
        ax.grid(True, alpha=0.3)
        ax.legend(loc=loc, fontsize=8, framealpha=0.8)
    for ax in (a, b):
        ax.tick_params(labelbottom=True)
    d.set_xlabel("time since tracking started [s]")
    e.set_xlabel("time since tracking started [s]")
    f.grid(True, alpha=0.3)
    if after is not None:
        f.legend(loc="upper left", fontsize=8, markerscale=4)
    fig.suptitle(_title(table), fontsize=12)
    fig.tight_layout()
    return fig


def _write(fig: Any, path: str | Path) -> Path:
    p = Path(path)
    fig.savefig(p, dpi=110)
    _mpl().close(fig)
    return p


def save(table: Any, path: str | Path, whatif: Any = None) -> Path:
    """Write the figure to ``path`` (.png or .svg)."""
    return _write(figure(table, whatif), path)


def compare_figure(tables: list[Any], labels: list[str]) -> Any:
    """`replay --compare --plot`: (a) the reference and each log's joint, (b) each log's
    joint error, against time since its tracking started, one colour per log."""
    plt = _mpl()
    fig, (a, b) = plt.subplots(2, 1, figsize=(14, 9), sharex=True)
    cmap = plt.get_cmap("tab10" if len(tables) <= 10 else "tab20")     # one colour per log, up to 20
    colours = [cmap(i) for i in range(cmap.N)]
    for i, (table, label) in enumerate(zip(tables, labels)):
        rows, t = _running(table)
        if not len(rows):
            continue
        colour = colours[i % len(colours)]
        sel = _decimate(len(t))
        if i == 0:
            a.plot(t[sel], table["reference"][rows][sel], color="0.2", lw=1.0, ls="--", label="reference θ_d")
        a.plot(t[sel], table["joint_position"][rows][sel], color=colour, lw=1.0, label=label)
        _envelope(b, t, table["error"][rows] * 1e3, color=colour, lw=0.7, label=label)
    a.set(title="(a) Reference and joint position", ylabel="position [rad]")
    b.set(title="(b) Joint error e = θ − θ_d", ylabel="error [mrad]", xlabel="time since tracking started [s]")
    b.axhline(0.0, color="0.5", lw=0.5)
    for ax in (a, b):
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=8, framealpha=0.8)
    fig.suptitle(f"bowdend replay --compare: {len(tables)} logs", fontsize=12)
    fig.tight_layout()
    return fig


def save_compare(tables: list[Any], labels: list[str], path: str | Path) -> Path:
    """Write the comparison overlay to ``path`` (.png or .svg)."""
    return _write(compare_figure(tables, labels), path)
