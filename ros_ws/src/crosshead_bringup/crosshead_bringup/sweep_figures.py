"""The figure of ``crosshead sweep``: box plots of a per-case figure per strategy, one panel
per scenario (and plant)."""
from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any


def box_plots(grouped: Mapping[str, Mapping[str, Sequence[dict[str, Any]]]], path: Path,
              value: Callable[[dict[str, Any]], float], *, ylabel: str = "e_xy max - kinematic floor [mm]") -> Path:
    """Write ``path`` (PNG): for each group (a panel) the distribution of ``value(record)``
    over its finished cases (status ok), one box per strategy (median, quartiles, whiskers at
    1.5 IQR, outliers as points), with the case count under each box.

    Args:
        grouped: {panel title: {strategy: [records]}} (``sweep.groups``).
        path: the PNG to write.
        value: the figure of one record (e.g. ``sweep.e_xy_over_floor``) [mm].
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = list(grouped.items()) or [("no cases", {})]
    cols = min(3, len(panels))
    rows = math.ceil(len(panels) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols + 0.6, 3.8 * rows), squeeze=False)
    for ax, (title, by_strategy) in zip(axes.flat, panels):
        names = list(by_strategy)
        data = []
        for name in names:
            vals = [value(r) for r in by_strategy[name] if r["status"] == "ok"]
            data.append([v for v in vals if math.isfinite(v)])
        filled = [i for i, d in enumerate(data) if d]
        if filled:
            ax.boxplot([data[i] for i in filled], positions=[i + 1 for i in filled], widths=0.6,
                       flierprops={"markersize": 3})
        else:
            ax.text(0.5, 0.5, "no finished case", ha="center", va="center", transform=ax.transAxes)
        ax.set_xticks(range(1, len(names) + 1))
        ax.set_xticklabels([f"{n}\n({len(d)})" for n, d in zip(names, data)], fontsize=8)
        ax.set_xlim(0.4, len(names) + 0.6)
        ax.set_title(title, fontsize=10)
        ax.axhline(0.0, color="0.5", lw=0.8, ls=":")     # at the floor
        ax.grid(True, axis="y", alpha=0.3)
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    for ax in axes[:, 0]:
        ax.set_ylabel(ylabel)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
