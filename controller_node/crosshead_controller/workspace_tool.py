"""Workspace maps as PNG: anti-backlash regions for a sign pattern, and conditioning.

Anti-backlash (paper 001 eqs. 8-10, Fig. 4): torques keep the signs S (S_i u_i > 0) for
every platform force F exactly where some xi > 0 solves J_S^T xi = 0 with J_S = diag(S) J,
i.e. some positive combination of the rows of J_S closes a polygon. With one redundant
drive the solutions xi are multiples of the null direction n of J^T, so the condition is
that n (suitably oriented) has the signs of S; the tool solves the LP per pose
(``--method lp``, any number of drives) or uses that sign test (``--method null``, fast), and
both agree. ``--force`` maps instead where one given force is achievable with the pattern,
a minimum magnitude and the drive limit (the 1-D interval test).

Usage::

    python -m crosshead_controller.workspace_tool antibacklash --sign 1 -1 1 -1 --out ab.png
    python -m crosshead_controller.workspace_tool conditioning --psi 0.3 --out cond.png

``main(argv)`` returns the exit code, for the suite's ``crosshead workspace`` command.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass

import numpy as np

from crosshead_model import kernels
from crosshead_model.errors import CrossheadError
from crosshead_model.geometry import Geometry, load_robot
from crosshead_model.kinematics import SINGULAR_COS, packed_geometry
from crosshead_model.redundancy_resolution import (
    antibacklash_for_all_forces_lp,
    antibacklash_interval,
    antibacklash_margin,
    check_sign_pattern,
)
from crosshead_model.workspace import workspace_map


@dataclass(frozen=True)
class RegionMap:
    """An anti-backlash region over an x-y grid at one psi; arrays are (len(y), len(x)).

    Attributes:
        x, y: grid [m]. psi: orientation [rad]. sign: the pattern (4,).
        reachable: the pose can be assembled.
        inside: the pattern is admissible there (NaN-free bool; False where unreachable).
        margin: min_i S_i n_i of the oriented unit null vector (> 0 inside; NaN unreachable).
    """

    x: np.ndarray
    y: np.ndarray
    psi: float
    sign: np.ndarray
    reachable: np.ndarray
    inside: np.ndarray
    margin: np.ndarray

    @property
    def inside_fraction(self) -> float:
        """Share of the reachable grid inside the region."""
        n = int(self.reachable.sum())
        return float(self.inside.sum() / n) if n else 0.0


def _jacobian(geometry: Geometry, pose: np.ndarray, table: np.ndarray, jac: np.ndarray) -> bool:
    bad = kernels.leg_table(packed_geometry(geometry), pose, table)
    if bad or np.any(np.abs(table[:, kernels.L_COSG]) >= SINGULAR_COS):
        return False
    kernels.jacobian_from_table(table, jac)
    return True


def antibacklash_region(geometry: Geometry, x, y, psi: float, sign, *, method: str = "lp", force=None,
                        min_magnitude: float = 0.0, limit: float | None = None) -> RegionMap:
    """Where the sign pattern admits anti-backlash torques.

    Args:
        method: "lp" (paper 001 eq. 10 solved by linear programming per pose) or "null" (the
            sign test of the null direction; same answer with one redundant drive).
        force: if given (3,), map where this platform force is achievable with the pattern,
            ``min_magnitude`` and ``limit`` instead of "for every force".

    Raises:
        ValueError: bad sign pattern or method.
    """
    if method not in ("lp", "null"):
        raise ValueError(f"method must be lp or null, got {method!r}")
    s = check_sign_pattern(sign)
    xs, ys = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    shape = (ys.size, xs.size)
    reach = np.zeros(shape, dtype=bool)
    inside = np.zeros(shape, dtype=bool)
    margin = np.full(shape, np.nan)
    table, jac = np.empty((4, kernels.L_SIZE)), np.empty((4, 3))
    for iy, yv in enumerate(ys):
        for ix, xv in enumerate(xs):
            if not _jacobian(geometry, np.array([xv, yv, psi]), table, jac):
                continue
            reach[iy, ix] = True
            margin[iy, ix] = antibacklash_margin(jac, s)
            if force is not None:
                lo, hi = antibacklash_interval(jac, force, s, min_magnitude=min_magnitude, limit=limit)
                inside[iy, ix] = lo <= hi
            elif method == "lp":
                inside[iy, ix] = antibacklash_for_all_forces_lp(jac, s).feasible
            else:
                inside[iy, ix] = margin[iy, ix] > 0
    return RegionMap(xs, ys, float(psi), s, reach, inside, margin)


def _figure():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_region(region: RegionMap, path: str, *, title: str | None = None) -> None:
    """Write the region map as a PNG: margin colour map, region boundary, unreachable grey."""
    plt = _figure()
    fig, ax = plt.subplots(figsize=(6.0, 5.2), dpi=110)
    extent = [region.x[0], region.x[-1], region.y[0], region.y[-1]]
    shown = np.where(region.inside, region.margin, np.nan)
    ax.imshow(np.where(region.reachable, 0.0, np.nan), origin="lower", extent=extent, cmap="Greys",
              vmin=-1, vmax=1, aspect="equal")
    im = ax.imshow(shown, origin="lower", extent=extent, cmap="viridis", aspect="equal")
    if region.reachable.any() and region.inside.any() and not region.inside[region.reachable].all():
        ax.contour(region.x, region.y, region.inside.astype(float), levels=[0.5], colors="k", linewidths=1.0)
    fig.colorbar(im, ax=ax, label="min_i S_i n_i (inside the region)")
    pattern = " ".join(f"{int(v):+d}" for v in region.sign)
    ax.set_title(title or f"anti-backlash region, S = [{pattern}], psi = {region.psi:.2f} rad\n"
                          f"{100 * region.inside_fraction:.0f}% of the reachable grid (grey: outside)", fontsize=9)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_conditioning(geometry: Geometry, x, y, psi: float, path: str) -> None:
    """Write the inverse condition number map (and the worst 3-leg subset's) as a PNG."""
    wm = workspace_map(geometry, x, y, psi)
    plt = _figure()
    fig, axes = plt.subplots(1, 2, figsize=(10.0, 4.4), dpi=110)
    extent = [wm.x[0], wm.x[-1], wm.y[0], wm.y[-1]]
    for ax, data, label in ((axes[0], wm.inverse_condition, "inverse condition of J (4 legs)"),
                            (axes[1], wm.worst_subset_inverse_condition, "worst 3-leg subset")):
        im = ax.imshow(np.where(wm.reachable, data, np.nan), origin="lower", extent=extent, cmap="magma",
                       vmin=0.0, vmax=1.0, aspect="equal")
        ax.set_title(f"{label}, psi = {psi:.2f} rad", fontsize=9)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        fig.colorbar(im, ax=ax)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="crosshead_controller.workspace_tool",
                                description="PNG maps of anti-backlash regions and conditioning")
    sub = p.add_subparsers(dest="command", required=True)
    for name in ("antibacklash", "conditioning"):
        q = sub.add_parser(name)
        q.add_argument("--robot", default=None, help="robot YAML (default: the default robot)")
        q.add_argument("--psi", type=float, default=0.0, help="platform orientation [rad]")
        q.add_argument("--range", type=float, default=0.15, help="half width of the x-y grid [m]")
        q.add_argument("--grid", type=int, default=61, help="grid points per axis")
        q.add_argument("--out", required=True, help="PNG file to write")
        if name == "antibacklash":
            q.add_argument("--sign", type=float, nargs=4, default=[1, -1, 1, -1], help="sign pattern")
            q.add_argument("--method", choices=("lp", "null"), default="lp")
            q.add_argument("--force", type=float, nargs=3, default=None,
                           help="map one platform force [N N N m] instead of every force")
            q.add_argument("--min-magnitude", type=float, default=0.0, help="minimum |u_i| [N m] (with --force)")
            q.add_argument("--limit", type=float, default=None, help="drive limit [N m] (with --force)")
    return p


def main(argv=None) -> int:
    """Command line entry; returns the exit code (2 on bad arguments or input)."""
    args = _parser().parse_args(argv)
    if args.grid < 2 or not np.isfinite(args.range) or args.range <= 0:
        print(f"--grid must be >= 2 and --range positive, got {args.grid} and {args.range}", file=sys.stderr)
        return 2
    try:
        geometry = load_robot(args.robot).geometry
        axis = np.linspace(-args.range, args.range, args.grid)
        if args.command == "antibacklash":
            region = antibacklash_region(geometry, axis, axis, args.psi, args.sign, method=args.method,
                                         force=args.force, min_magnitude=args.min_magnitude, limit=args.limit)
            plot_region(region, args.out)
            print(f"{args.out}: pattern {[int(v) for v in region.sign]} admissible on "
                  f"{100 * region.inside_fraction:.1f}% of the reachable grid at psi = {args.psi} rad")
        else:
            plot_conditioning(geometry, axis, axis, args.psi, args.out)
            print(f"{args.out}: conditioning map at psi = {args.psi} rad")
    except (CrossheadError, ValueError, OSError) as exc:
        print(f"workspace_tool: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
