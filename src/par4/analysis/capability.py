"""Force capability: what plate forces the motors can give at a pose.

With every |tau_i| <= tau_max the plate forces F = J_m^T tau (eq 16) fill
the *force polytope*, a zonotope: the sum of the segments
tau_max [-1, 1] J_i over the rows J_i of J_m.  Its facets have normals
u_ij = J_i x J_j (one pair of rows each, both signs) at distance
h(u) / |u| from the origin, with the support function
h(u) = tau_max sum_k |J_k . u|.

*Without the null space* the torques are the pseudo-inverse ones of eq (18),
tau = H^T F (H^T = J_m (J_m^T J_m)^-1); the reachable forces are then the
smaller polytope |h_i . F| <= tau_max over the rows h_i of H^T.  For n = 3
both sets are the same parallelepiped (the distribution is unique).

Every quantity here is exact geometry; :func:`max_force_lp` solves the same
problem with ``scipy.optimize.linprog`` for checking.

Shapes: J is (n, 3), one row per driven motor; directions are (3,) and are
normalised.  Forces in [N], torques in [N m].
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from par4.errors import ConfigError
from par4.io import dumps

__all__ = [
    "ForcePolytope",
    "capability",
    "direction_gain",
    "force_polytope",
    "isotropic_force",
    "max_force",
    "max_force_lp",
    "pinv_matrix",
    "save_workspace",
    "workspace_map",
]


def _J(J) -> np.ndarray:
    J = np.ascontiguousarray(J, dtype=float)
    if J.ndim != 2 or J.shape[1] != 3 or J.shape[0] < 3 or not np.all(np.isfinite(J)):
        raise ConfigError(f"J_m has shape {J.shape}: expected (n, 3) finite with n >= 3")
    return J


def _unit(d) -> np.ndarray:
    d = np.asarray(d, dtype=float)
    nrm = float(np.linalg.norm(d)) if d.shape == (3,) else 0.0
    if not (nrm > 0 and math.isfinite(nrm)):
        raise ConfigError(f"direction = {np.asarray(d).tolist()}: expected 3 finite numbers, not all 0")
    return d / nrm


def pinv_matrix(J) -> np.ndarray:
    """H^T = J_m (J_m^T J_m)^-1, eqs (17)-(18), shape (n, 3) [1/m -> N m per N]."""
    J = _J(J)
    return J @ np.linalg.inv(J.T @ J)


class ForcePolytope(NamedTuple):
    """The force polytope {J_m^T tau : |tau_i| <= tau_max} as vertices and facets.

    vertices : ndarray, shape (m, 3) [N]
    normals : ndarray, shape (k, 3), unit outward facet normals
    offsets : ndarray, shape (k,) [N]: the polytope is normals @ F <= offsets
    """

    vertices: np.ndarray
    normals: np.ndarray
    offsets: np.ndarray


def _facets(J, tau_max):
    """Unit facet normals (both signs) and offsets of the zonotope of the rows of J."""
    normals, offsets = [], []
    scale = float(np.max(np.linalg.norm(J, axis=1)))
    for i, j in itertools.combinations(range(J.shape[0]), 2):
        u = np.cross(J[i], J[j])
        nu = float(np.linalg.norm(u))
        if nu <= 1e-12 * scale * scale:
            continue  # parallel rows generate no facet of their own
        u = u / nu
        h = tau_max * float(np.sum(np.abs(J @ u)))
        normals += [u, -u]
        offsets += [h, h]
    return np.array(normals), np.array(offsets)


def force_polytope(J, tau_max: float) -> ForcePolytope:
    """Vertices and facets of the force polytope at J_m (with the null space).

    Parameters
    ----------
    J : array_like, shape (n, 3)
        J_m of the driven motors [rad/m].
    tau_max : float
        Torque limit [N m].
    """
    from scipy.spatial import ConvexHull

    J = _J(J)
    normals, offsets = _facets(J, tau_max)
    corners = tau_max * np.array(list(itertools.product((-1.0, 1.0), repeat=J.shape[0]))) @ J
    hull = ConvexHull(corners)
    return ForcePolytope(corners[hull.vertices], normals, offsets)


def _minmax_peak(J, d) -> float:
    """min over null-space torques of max_i |tau_i| for J_m^T tau = d."""
    from par4.control.distribution import apply_distribution, minmax_lp

    if J.shape[0] <= 4:
        tau, _ = apply_distribution("minmax", J, d)
    else:
        tau = minmax_lp(J, d)
    return float(np.max(np.abs(tau)))


def max_force(J, direction, tau_max: float, null_space: bool = True) -> float:
    """Largest plate force [N] along a direction with every |tau_i| <= tau_max.

    With the null space it is tau_max / m(d), m(d) the smallest possible
    largest torque for a unit force d (the ``minmax`` distribution, exact for
    n <= 4, an LP beyond); without it, tau_max / max_i |h_i . d| (eq 18).
    """
    J = _J(J)
    d = _unit(direction)
    if null_space:
        return tau_max / _minmax_peak(J, d)
    return tau_max / float(np.max(np.abs(pinv_matrix(J) @ d)))


def max_force_lp(J, direction, tau_max: float, null_space: bool = True) -> float:
    """:func:`max_force` by ``scipy.optimize.linprog``, for checking.

    max s  s.t.  J_m^T tau = s d,  |tau_i| <= tau_max, and without the null
    space also N^T tau = 0 (tau in the range of J_m, i.e. tau = H^T F).
    """
    from scipy.linalg import null_space as nullsp
    from scipy.optimize import linprog

    J = _J(J)
    d = _unit(direction)
    n = J.shape[0]
    A_eq = np.hstack([J.T, -d[:, None]])
    b_eq = np.zeros(3)
    if not null_space and n > 3:
        N = nullsp(J.T)
        A_eq = np.vstack([A_eq, np.hstack([N.T, np.zeros((N.shape[1], 1))])])
        b_eq = np.zeros(A_eq.shape[0])
    c = np.zeros(n + 1)
    c[-1] = -1.0
    res = linprog(c, A_eq=A_eq, b_eq=b_eq, bounds=[(-tau_max, tau_max)] * n + [(0, None)], method="highs")
    if res.status != 0:
        raise RuntimeError(f"max_force_lp: linprog failed ({res.message})")
    return float(res.x[-1])


def isotropic_force(J, tau_max: float, null_space: bool = True) -> float:
    """Largest force [N] available in every direction: the inscribed ball's radius.

    With the null space, the smallest facet distance of the zonotope; without,
    min_i tau_max / |h_i| over the rows of H^T.
    """
    J = _J(J)
    if null_space:
        _, offsets = _facets(J, tau_max)
        return float(np.min(offsets))
    return float(tau_max / np.max(np.linalg.norm(pinv_matrix(J), axis=1)))


def direction_gain(J, tau_max: float, n_directions: int = 200, seed: int = 0) -> dict:
    """Null-space gain of the largest force over random unit directions.

    Returns the mean, minimum and maximum of
    max_force(with) / max_force(without) - 1 over ``n_directions`` uniform
    directions (a fraction; 0.17 means 17 % more force).
    """
    J = _J(J)
    rng = np.random.default_rng(seed)
    D = rng.normal(size=(n_directions, 3))
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    H = pinv_matrix(J)
    if J.shape[0] == 3:
        return {"mean": 0.0, "min": 0.0, "max": 0.0, "n": n_directions}
    # (force with) / (force without) - 1 = (pinv's peak torque) / (minmax's) - 1
    g = np.array([float(np.max(np.abs(H @ d))) / _minmax_peak(J, d) - 1 for d in D])
    return {"mean": float(np.mean(g)), "min": float(np.min(g)), "max": float(np.max(g)), "n": n_directions}


def capability(arms, X, direction=None) -> dict:
    """Force capability of an arm set at a pose, with and without the null space.

    Parameters
    ----------
    arms : ArmSet or Robot
        The robot (see :mod:`par4.analysis.arms`).
    X : array_like, shape (3,)
        Plate position [m].
    direction : array_like, shape (3,), optional
        Also report the largest force along it.

    Returns
    -------
    dict
        ``isotropic_force`` and ``isotropic_force_pinv`` [N], ``isotropic_gain``,
        ``condition_number`` of the driven J_m, ``reach_margin`` (smallest over
        arms), and with ``direction`` ``max_force``, ``max_force_pinv`` [N].
    """
    from par4.analysis.arms import ArmSet
    from par4.model.kinematics import condition_number, jacobian, reach_margin

    X = np.asarray(X, dtype=float)
    J = arms.motor_jacobian(X) if isinstance(arms, ArmSet) else jacobian(arms, X)
    tau = arms.tau_max
    iso, iso0 = isotropic_force(J, tau, True), isotropic_force(J, tau, False)
    out = {
        "pose": X.tolist(),
        "n_motors": int(J.shape[0]),
        "tau_max": float(tau),
        "isotropic_force": iso,
        "isotropic_force_pinv": iso0,
        "isotropic_gain": iso / iso0 - 1,
        "condition_number": condition_number(J),
        "reach_margin": float(np.min(reach_margin(arms, X))),
    }
    if direction is not None:
        out["direction"] = _unit(direction).tolist()
        out["max_force"] = max_force(J, direction, tau, True)
        out["max_force_pinv"] = max_force(J, direction, tau, False)
    return out


def workspace_map(
    arms, z: float = -0.58, extent: float = 0.35, n: int = 41, directions: int = 0, seed: int = 0
) -> dict:
    """Maps over the horizontal plane at height z: x, y in [-extent, extent].

    Parameters
    ----------
    arms : ArmSet
        The robot.
    z : float
        Plane height [m].
    extent : float
        Half-width of the square grid [m].
    n : int
        Grid points per side.
    directions : int
        If > 0, also ``direction_gain_mean`` and ``direction_gain_max``: the
        null-space gain of the largest force over this many random unit
        directions (the same directions at every point) at each point.
    seed : int
        Seed of those directions.

    Returns
    -------
    dict of ndarray
        ``x`` (n,), ``y`` (n,) [m]; (n, n) arrays indexed [iy, ix]:
        ``isotropic_force``, ``isotropic_force_pinv`` [N], ``gain`` (with over
        without, minus 1), ``condition_number``, ``reach_margin``; NaN where a
        pose is unreachable (reach margin <= 0).
    """
    from par4.model.kinematics import condition_number, reach_margin

    xs = np.linspace(-extent, extent, n)
    ys = np.linspace(-extent, extent, n)
    keys: tuple[str, ...] = ("isotropic_force", "isotropic_force_pinv", "gain", "condition_number", "reach_margin")
    if directions:
        keys += ("direction_gain_mean", "direction_gain_max")
    out: dict[str, Any] = {k: np.full((n, n), np.nan) for k in keys}
    tau = arms.tau_max
    for iy, y in enumerate(ys):
        for ix, x in enumerate(xs):
            X = np.array([x, y, z])
            m = float(np.min(reach_margin(arms, X)))
            if not m > 1e-3:
                out["reach_margin"][iy, ix] = m if math.isfinite(m) else np.nan
                continue
            J = arms.motor_jacobian(X)
            a, b = isotropic_force(J, tau, True), isotropic_force(J, tau, False)
            out["isotropic_force"][iy, ix] = a
            out["isotropic_force_pinv"][iy, ix] = b
            out["gain"][iy, ix] = a / b - 1
            out["condition_number"][iy, ix] = condition_number(J)
            out["reach_margin"][iy, ix] = m
            if directions:
                g = direction_gain(J, tau, directions, seed)
                out["direction_gain_mean"][iy, ix] = g["mean"]
                out["direction_gain_max"][iy, ix] = g["max"]
    out["x"], out["y"], out["z"] = xs, ys, float(z)
    return out


def _summary(maps, radius: float = 0.3) -> dict:
    xx, yy = np.meshgrid(maps["x"], maps["y"])
    inside = np.hypot(xx, yy) <= radius + 1e-12
    s = {"z": maps["z"], "summary_radius": radius}
    for k in (
        "isotropic_force",
        "isotropic_force_pinv",
        "gain",
        "condition_number",
        "reach_margin",
        "direction_gain_mean",
        "direction_gain_max",
    ):
        if k not in maps:
            continue
        v = maps[k][inside]
        v = v[np.isfinite(v)]
        s[k] = {"min": float(v.min()), "mean": float(v.mean()), "max": float(v.max())} if v.size else None
    s["reachable_fraction"] = float(np.mean(np.isfinite(maps["isotropic_force"][inside])))
    return s


def save_workspace(maps: dict, out, title: str = "", record: dict | None = None) -> dict:
    """Write ``workspace.npz``, ``workspace.json`` (summary within r <= 0.3 m) and ``workspace.png``.

    ``record`` (what the maps were computed for: robot, plane, grid, ...) is
    stored in ``workspace.json`` under ``config``, with par4's version.
    Returns the summary.
    """
    import matplotlib

    from par4 import __version__

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / "workspace.npz", **{k: np.asarray(v) for k, v in maps.items()})  # type: ignore[arg-type]
    summ = _summary(maps)
    record = {"par4_version": __version__, **(record or {})}
    from par4.units import units_of

    (out / "workspace.json").write_text(dumps({**summ, "units": units_of(summ), "config": record}, indent=2))
    panels = [
        ("isotropic_force", "isotropic force, null space [N]"),
        ("isotropic_force_pinv", "isotropic force, pinv only [N]"),
        ("gain", "null-space gain (with/without - 1)"),
        ("condition_number", "cond(J_m)"),
        ("reach_margin", "reach margin (min over arms)"),
    ]
    if "direction_gain_mean" in maps:
        panels.insert(3, ("direction_gain_mean", "mean gain along random directions"))
    fig, axes = plt.subplots(1, len(panels), figsize=(4.4 * len(panels), 4.4))
    ext = [maps["x"][0], maps["x"][-1], maps["y"][0], maps["y"][-1]]
    for ax, (k, label) in zip(axes, panels):
        im = ax.imshow(maps[k], origin="lower", extent=ext, cmap="viridis")
        ax.add_patch(plt.Circle((0, 0), 0.3, fill=False, color="w", ls="--", lw=1))
        ax.set_title(label, fontsize=9)
        ax.set_xlabel("x [m]")
        fig.colorbar(im, ax=ax, shrink=0.8)
    axes[0].set_ylabel("y [m]")
    fig.suptitle(f"{title} z = {maps['z']:.3f} m (dashed: r = 0.3 m)")
    fig.tight_layout()
    fig.savefig(out / "workspace.png", dpi=110)
    plt.close(fig)
    return summ
