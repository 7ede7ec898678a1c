"""The PNG figures of ``crosshead report``, drawn from plain arrays.

``report.png``: the platform path against the reference, the tracking errors with the
kinematic floor, the drive efforts and the internal torque (on a robot whose third task
coordinate is a length, the Delta's z, the path in a second projection x-z instead: it has
no internal torque); ``calibration.png``: the
convergence of the calibration (RMS standard deviation of the lengths), when the bag has
estimates. :func:`draw_figures` takes the arrays (:data:`FIGURE_ARRAYS`) and needs nothing
but numpy and matplotlib, so that the report can also have them drawn by a helper process
that runs this file as a script, beside its own work::

    python report_figures.py      # reads one line from stdin: a pickle file of
                                  # {"arrays": {...}, "out_dir": "..."}; writes the PNGs

The helper exits 0 when both figures are written, 1 (with the reason on stderr) otherwise.
"""
from __future__ import annotations

import pickle
import sys
from collections.abc import Mapping
from pathlib import Path

import numpy as np

#: What draw_figures takes: name -> (shape, meaning).
FIGURE_ARRAYS = {
    "t": ("(N,)", "stamps of the run's steps [s]"),
    "pose": ("(N, 3)", "true platform pose (the task coordinates: [m, m, rad] on the Crosshead)"),
    "reference": ("(N, 3)", "reference pose at the same stamps"),
    "floor": ("(N,)", "kinematic floor: |FK_nominal(encoders) - truth| in x, y [m]"),
    "torques": ("(N, n)", "drive efforts [N m or N]"),
    "internal": ("(N,)", "internal torque |(I - J J+) u| [N m]"),
    "calibration_t": ("(M,)", "times of the calibration estimates [s] (M may be 0)"),
    "calibration_std": ("(M,)", "RMS standard deviation of the geometry lengths [m]"),
    "task_names": ("(3,)", "names of the task coordinates (optional; default x, y, psi)"),
    "task_units": ("(3,)", "their units (optional; default m, m, rad)"),
    "effort_unit": ("()", "unit of the drive efforts (optional; default N m)"),
    "drive_names": ("(n,)", "names of the drives (optional; default drive 1..n)"),
    "fault_injected_t": ("(F,)", "times faults were injected [s] (optional; drawn as red lines)"),
    "fault_detected_t": ("(D,)", "times the controller detected a fault [s] (optional; dashed lines)"),
    "latency_counts": ("(B,)", "free-run: state-to-command latencies in LATENCY_BIN-wide bins from 0, the last "
                               "one open-ended (B may be 0)"),
}
#: Width of a bin of the latency histogram [s] (as the drive node counts them).
LATENCY_BIN = 250e-6
#: Resolution of the PNG figures [dots per inch].
FIGURE_DPI = 90
#: zlib level of the PNG files: 1 writes them several times faster than the default 6, for
#: files about a tenth larger.
PNG_COMPRESS_LEVEL = 1
# Margins (fractions of the figure): what tight_layout chooses for these labels, fixed,
# because computing it costs one more drawing of the figure.
_REPORT_MARGINS = {"left": 0.06, "right": 0.985, "bottom": 0.07, "top": 0.965, "wspace": 0.17, "hspace": 0.27}
_CALIBRATION_MARGINS = {"left": 0.1, "right": 0.97, "bottom": 0.13, "top": 0.91}
#: Most points a line is drawn with. Longer series are thinned for display only (the
#: report's figures use every sample): a time series keeps the smallest and the largest
#: sample of each run of consecutive samples, so that no spike is lost; the path keeps
#: every k-th pose.
MAX_LINE_POINTS = 4000
# At most this many intervals between ticks: every tick is several artists to lay out and draw.
_TICK_BINS = 6


def _titled(ax, title: str, **labels: str) -> None:
    """Title (at a fixed height: placing it automatically costs a layout of the tick labels),
    axis labels and the tick density of one axes."""
    ax.set_title(title, y=1.0)
    ax.set(**labels)
    ax.locator_params(nbins=_TICK_BINS)


def _figure(width: float, height: float, margins: Mapping[str, float]):
    """A Figure on the Agg canvas (no pyplot: no global figure state to clean up)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height))
    FigureCanvasAgg(fig)
    fig.subplots_adjust(**margins)
    return fig


def _envelope(values: np.ndarray) -> np.ndarray:
    """Indices of the samples of a series (N,) to draw, in order (see MAX_LINE_POINTS)."""
    n = values.size
    if n <= MAX_LINE_POINTS:
        return np.arange(n)
    run = -(-n // (MAX_LINE_POINTS // 2))          # samples per run
    runs = n // run
    blocks = values[:runs * run].reshape(runs, run)
    starts = np.arange(runs) * run
    # argmin and argmax pick a NaN when a run has one: the line shows the gap
    return np.unique(np.concatenate([starts + np.argmin(blocks, axis=1), starts + np.argmax(blocks, axis=1),
                                     np.arange(runs * run, n)]))


def _series(ax, t: np.ndarray, values: np.ndarray, *args, **kwargs) -> None:
    """Plot a time series, thinned to MAX_LINE_POINTS."""
    keep = _envelope(values)
    ax.plot(t[keep], values[keep], *args, **kwargs)


def _path(ax, xy: np.ndarray, *args, **kwargs) -> None:
    """Plot a path (N, 2) [m] in mm, every k-th pose (and the last) of a long one."""
    n = xy.shape[0]
    keep = np.unique(np.r_[0:n:max(1, -(-n // MAX_LINE_POINTS)), n - 1]) if n else np.arange(0)
    ax.plot(xy[keep, 0] * 1e3, xy[keep, 1] * 1e3, *args, **kwargs)


def _save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=FIGURE_DPI, pil_kwargs={"compress_level": PNG_COMPRESS_LEVEL})
    return path


def _latency(ax, counts: np.ndarray) -> None:
    """Histogram of the state-to-command latency, with the control period's multiples."""
    edges = np.arange(counts.size) * LATENCY_BIN * 1e3
    ax.bar(edges, counts, width=LATENCY_BIN * 1e3, align="edge", color="tab:blue")
    _titled(ax, "state -> command latency (drive node)", xlabel=f"latency [ms] (last bin: >= {edges[-1]:.2f})",
            ylabel="steps")
    from matplotlib.ticker import LogFormatter
    ax.set_yscale("log")        # after _titled: a log axis takes no tick count
    ax.yaxis.set_major_formatter(LogFormatter())


def figure_paths(arrays: Mapping[str, np.ndarray], out_dir: str | Path) -> list[Path]:
    """The files :func:`draw_figures` writes for these arrays."""
    out_dir = Path(out_dir)
    return [out_dir / "report.png"] + ([out_dir / "calibration.png"] if len(arrays["calibration_t"]) else [])


def draw_figures(arrays: Mapping[str, np.ndarray], out_dir: str | Path) -> list[Path]:
    """Write report.png, and calibration.png when there are estimates, to out_dir.

    Args:
        arrays: the arrays of :data:`FIGURE_ARRAYS`.

    Returns:
        The paths written.
    """
    out_dir = Path(out_dir)
    t, pose, reference = arrays["t"], arrays["pose"], arrays["reference"]
    latency = np.asarray(arrays.get("latency_counts", np.zeros(0)))
    if latency.size:            # free-run: a third column for the loop's latency
        fig = _figure(18, 8, {**_REPORT_MARGINS, "left": 0.04, "wspace": 0.2})
        grid = fig.subplots(2, 3)
        axes, extra = grid[:, :2], grid[:, 2]
        _latency(extra[0], latency)
        extra[1].set_axis_off()
    else:
        fig = _figure(12, 8, _REPORT_MARGINS)
        axes = fig.subplots(2, 2)
    names = [str(v) for v in arrays.get("task_names", ("x", "y", "psi"))]
    units = [str(v) for v in arrays.get("task_units", ("m", "m", "rad"))]
    effort = str(arrays.get("effort_unit", "N m"))
    drives = [str(v) for v in arrays.get("drive_names", [f"drive {i + 1}" for i in range(arrays["torques"].shape[1])])]
    spatial = units[2] == "m"
    ax = axes[0, 0]
    _path(ax, reference[:, :2], "k--", lw=1, label="reference")
    _path(ax, pose[:, :2], lw=1, label="platform (truth)")
    _titled(ax, "platform path" + (" from above" if spatial else ""), xlabel="x [mm]", ylabel="y [mm]")
    ax.axis("equal")
    ax.legend()
    ax = axes[0, 1]
    diff = pose - reference
    third = "mm" if spatial else "mrad"
    _series(ax, t, np.hypot(diff[:, 0], diff[:, 1]) * 1e3, label="e_xy [mm]")
    _series(ax, t, np.abs(diff[:, 2]) * 1e3, label=f"e_{names[2]} [{third}]")
    _series(ax, t, arrays["floor"] * 1e3, ":", label="kinematic floor [mm]")
    for k, when in enumerate(np.asarray(arrays.get("fault_injected_t", ()), dtype=float)):
        ax.axvline(when, color="tab:red", lw=1, label="fault injected" if k == 0 else None)
    for k, when in enumerate(np.asarray(arrays.get("fault_detected_t", ()), dtype=float)):
        ax.axvline(when, color="tab:red", lw=1, ls="--", label="fault detected" if k == 0 else None)
    _titled(ax, "tracking errors", xlabel="t [s]")
    ax.legend()
    ax = axes[1, 0]
    for i in range(arrays["torques"].shape[1]):
        _series(ax, t, arrays["torques"][:, i], lw=1, label=drives[i])
    _titled(ax, "drive " + ("torques" if effort == "N m" else "forces"), xlabel="t [s]", ylabel=f"u [{effort}]")
    ax.legend()
    ax = axes[1, 1]
    if spatial:
        # no internal torque without redundancy: the path seen from the side instead
        _path(ax, reference[:, [0, 2]], "k--", lw=1, label="reference")
        _path(ax, pose[:, [0, 2]], lw=1, label="platform (truth)")
        _titled(ax, "platform path from the side", xlabel="x [mm]", ylabel=f"{names[2]} [mm]")
        ax.axis("equal")
    else:
        _series(ax, t, arrays["internal"], lw=1)
        _titled(ax, "internal torque", xlabel="t [s]", ylabel="|(I - J J+) u| [N m]")
    paths = figure_paths(arrays, out_dir)
    _save(fig, paths[0])
    if len(paths) > 1:
        from matplotlib.ticker import LogFormatter

        fig = _figure(7, 4, _CALIBRATION_MARGINS)
        ax = fig.subplots()
        ax.semilogy(arrays["calibration_t"], arrays["calibration_std"] * 1e6, label="std, lengths [um]")
        # plain tick labels (30, 100): the default 10^x ones need matplotlib's mathtext parser
        ax.yaxis.set_major_formatter(LogFormatter())
        ax.yaxis.set_minor_formatter(LogFormatter(labelOnlyBase=False))
        ax.set_title("calibration convergence", y=1.0)
        ax.set(xlabel="t [s]")
        ax.xaxis.get_major_locator().set_params(nbins=_TICK_BINS)
        ax.legend()
        _save(fig, paths[1])
    return paths


def main() -> int:
    """The helper process: import matplotlib at once, then draw what stdin names."""
    import matplotlib.backends.backend_agg  # noqa: F401 - the slow part, done while the report works
    import matplotlib.figure  # noqa: F401

    line = sys.stdin.readline().strip()
    if not line:
        return 1                          # the report went on without figures
    try:
        with open(line, "rb") as handle:
            job = pickle.load(handle)
        draw_figures(job["arrays"], job["out_dir"])
    except Exception as exc:  # noqa: BLE001 - reported to the report, which draws them itself
        print(f"{type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
