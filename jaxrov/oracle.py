"""The oracle: does a collision-free path from the start to the exit gate exist at all?

A controller should not be blamed for a layout that no controller can cross. For each
layout, the oracle rasterises the workspace on a fine grid (cell size ``resolution_m``,
0.1 m by default), marks a cell free when its centre lies inside the workspace and outside
every obstacle inflated by the vehicle's safety radius (``r_i + r_safe``, the environment's
collision rule), and asks whether the start cell and a cell at the gate lie in one
4-connected free region (a flood fill; :func:`scipy.ndimage.label` labels every layout of a
chunk in one call).

What "solvable" means, precisely:

* **Geometric, not kinematic.** A path for the centre of a disc of radius ``r_safe``, with
  any curvature: the vehicle's 45-degree turn limit and 1 m steps are ignored, so the
  oracle is an upper bound on what any controller of this vehicle can reach.
* **Up to the grid.** The straight move between two adjacent free cell centres can dip into
  an inflated circle of radius ``R`` by at most the sagitta ``h^2 / (8 R)`` (under 1 mm for
  ``h`` = 0.1 m and the smallest inflated radius, 1.25 m). A gap narrower than about one
  cell may be missed, so a "blocked" verdict means "no passage wider than about ``h``".
* **Gate cells**: free cells within one cell of the exit side, level with the gate.

:func:`kinematic_solvable` asks the tighter, kinematic question: can *this vehicle*, flying
its own moves from the true start in still water, reach the gate within ``max_steps``
decisions? It is :func:`jaxrov.planner.kinematic_plan` per layout (a search over the
environment's own rules; a plan it finds is certain, "no plan" is up to its cells).

NumPy (plus SciPy, a dependency of JAX) only; the geometry is :mod:`jaxrov.grid`'s.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from jaxrov import grid, planner
from jaxrov.task import CorridorConfig

DEFAULT_RESOLUTION_M = 0.1
KINEMATIC_RESOLUTION_M = planner.RESOLUTION_M


def cell_centres(config: CorridorConfig, resolution_m: float):
    """Cell centres ``(H, W, 2)`` (NED metres) of a grid over the workspace's bounding box,
    with its origin (min corner) and shape."""
    ws = config.workspace.astype(np.float64)
    lo, hi = ws.min(0), ws.max(0)
    shape = tuple(int(np.ceil((hi[k] - lo[k]) / resolution_m)) for k in range(2))
    xs = lo[0] + (np.arange(shape[0]) + 0.5) * resolution_m
    ys = lo[1] + (np.arange(shape[1]) + 0.5) * resolution_m
    centres = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).astype(np.float32)
    return centres, lo, shape


def _static_masks(config: CorridorConfig, centres: np.ndarray, resolution_m: float):
    """Masks ``(H, W)`` shared by every layout: inside the workspace, and gate cells."""
    inside = grid.point_in_convex_polygon(centres, config.workspace)
    ws = config.workspace
    orient = float(np.sign(grid.signed_area(ws)))
    c, d = config.exit_side
    d_exit = grid.line_distance(centres, c, d) * orient  # >= 0 inside
    u = (d - c) / np.linalg.norm(d - c)
    s = (centres - c) @ u
    s0, s1 = sorted(float((g - c) @ u) for g in config.gate)
    gate = inside & (d_exit <= resolution_m) & (s >= s0) & (s <= s1)
    return inside, gate


def free_space(
    config: CorridorConfig, obstacles_ned, radii_m, resolution_m: float = DEFAULT_RESOLUTION_M
) -> np.ndarray:
    """Free cells ``(B, H, W)`` bool for obstacles ``(B, N, 2)`` and true radii ``(B, N)``.

    The cell centres form a tensor grid, so the squared distance to a circle splits into a
    north part ``(B, H)`` and an east part ``(B, W)``: one broadcast add per obstacle
    instead of a ``(B, H*W, N, 2)`` tensor (``tests/test_eval.py`` checks it against
    :func:`jaxrov.grid.circle_clearance`).
    """
    centres, _, shape = cell_centres(config, resolution_m)
    inside, _ = _static_masks(config, centres, resolution_m)
    xs, ys = centres[:, 0, 0], centres[0, :, 1]  # (H,), (W,)
    obstacles = np.asarray(obstacles_ned, np.float32)
    radii = np.asarray(radii_m, np.float32) + np.float32(config.safety_radius_m)
    free = np.broadcast_to(inside, (obstacles.shape[0],) + shape).copy()
    for n in range(obstacles.shape[1]):
        dx2 = (xs[None, :] - obstacles[:, n, 0:1]) ** 2  # (B, H)
        dy2 = (ys[None, :] - obstacles[:, n, 1:2]) ** 2  # (B, W)
        free &= dx2[:, :, None] + dy2[:, None, :] > (radii[:, n] ** 2)[:, None, None]
    return free


def solvable(
    config: CorridorConfig,
    start_pos_ned,
    obstacles_ned,
    radii_m,
    resolution_m: float = DEFAULT_RESOLUTION_M,
    chunk: int = 32,
) -> np.ndarray:
    """Whether each layout has a collision-free path from its start to the gate.

    ``start_pos_ned`` (B, 2), ``obstacles_ned`` (B, N, 2), ``radii_m`` (B, N) (true radii).
    Returns ``(B,)`` bool. ``chunk`` layouts are rasterised at a time (memory).
    """
    if not (np.isfinite(resolution_m) and resolution_m > 0):
        raise ValueError(f"resolution_m must be finite and > 0, got {resolution_m}")
    start = np.asarray(start_pos_ned, np.float64)
    obstacles = np.asarray(obstacles_ned, np.float32)
    radii = np.asarray(radii_m, np.float32)
    centres, lo, shape = cell_centres(config, resolution_m)
    _, gate = _static_masks(config, centres, resolution_m)
    idx = np.clip(np.floor((start - lo) / resolution_m).astype(int), 0, np.array(shape) - 1)
    # 4-connected in the plane, never across layouts (the chunk's leading axis).
    structure = np.zeros((3, 3, 3), bool)
    structure[1] = ndimage.generate_binary_structure(2, 1)
    out = np.zeros(start.shape[0], bool)
    for i in range(0, start.shape[0], chunk):
        free = free_space(config, obstacles[i : i + chunk], radii[i : i + chunk], resolution_m)
        labels, _ = ndimage.label(free, structure=structure)
        rows = np.arange(free.shape[0])
        start_label = labels[rows, idx[i : i + chunk, 0], idx[i : i + chunk, 1]]  # 0 if blocked
        gate_labels = np.where(gate[None], labels, -1)  # (b, H, W)
        reach = np.any(gate_labels == start_label[:, None, None], axis=(1, 2))
        out[i : i + chunk] = reach & (start_label > 0)
    return out


def solvable_layouts(config: CorridorConfig, layouts, resolution_m: float = DEFAULT_RESOLUTION_M):
    """:func:`solvable` for a batched :class:`jaxrov.env.Layout`."""
    return solvable(
        config,
        np.asarray(layouts.start_pos_ned),
        np.asarray(layouts.obstacles_ned),
        np.asarray(layouts.obstacle_radii_m),
        resolution_m,
    )


# ---- kinematic: the vehicle's own moves (jaxrov.planner) --------------------------------
def kinematic_solvable(
    config: CorridorConfig,
    start_pos_ned,
    start_heading_rad,
    obstacles_ned,
    radii_m,
    resolution_m: float = KINEMATIC_RESOLUTION_M,
) -> np.ndarray:
    """Whether :func:`jaxrov.planner.kinematic_plan` finds a plan, per layout: ``(B,)`` bool
    for starts (B, 2), headings (B,), obstacles (B, N, 2) and true radii (B, N)."""
    start = np.asarray(start_pos_ned, np.float32)
    heading = np.asarray(start_heading_rad, np.float32)
    obstacles = np.asarray(obstacles_ned, np.float32)
    radii = np.asarray(radii_m, np.float32)
    return np.asarray(
        [
            planner.kinematic_plan(
                config, start[i], heading[i], obstacles[i], radii[i], resolution_m=resolution_m
            )
            is not None
            for i in range(start.shape[0])
        ],
        bool,
    )


def kinematic_solvable_layouts(
    config: CorridorConfig, layouts, resolution_m: float = KINEMATIC_RESOLUTION_M
):
    """:func:`kinematic_solvable` for a batched :class:`jaxrov.env.Layout`."""
    return kinematic_solvable(
        config,
        np.asarray(layouts.start_pos_ned),
        np.asarray(layouts.start_heading_rad),
        np.asarray(layouts.obstacles_ned),
        np.asarray(layouts.obstacle_radii_m),
        resolution_m,
    )
