"""Pictures of the corridor task: the paper's 2D visualisation tool, in matplotlib.

Four kinds of figure, each a function that draws into an optional ``ax`` and returns it
(or the written path, for the GIF), so a notebook can compose them:

* :func:`plot_layout`: the workspace quadrilateral, its entry side, the exit side with its
  gate and the goal ``g``, the obstacles with their outline inflated by the safety radius
  (what collisions and the occupancy grid use), the start and its heading.
* :func:`plot_observation`: what the vehicle sees, drawn as the paper draws it: the
  virtual occupancy grid (cells at the detection distances ``d_j`` along the directions
  ``alpha_k``, occupied ones marked) and the boundary rays ``r_l`` cut at the workspace.
  :func:`plot_observation_vector` shows the same observation as the 84 numbers the
  policy receives (``o1`` goal cues, ``o2`` grid, ``o3`` rays).
* :func:`plot_trajectories`: one or several controllers' paths on one layout, each ended
  by a marker of its outcome (success, collision, out of area, timeout).
* :func:`animate_episode`: an animated GIF of an episode (``PillowWriter``).

Frames. The task lives in local NED metres (x north, y east, :mod:`jaxrov.frames`). The
figures put east ``y_NED`` on the horizontal axis and north ``x_NED`` on the vertical
axis (``frame="ned"``, north up, like a chart), which is the paper's image frame
(``x_img = y_NED``, ``y_img = -x_NED``) seen on a screen; ``frame="image"`` labels the
axes ``x_img``/``y_img`` instead and inverts the vertical axis, giving the same picture.

Geometry is never recomputed here: the grid and rays come from :mod:`jaxrov.task`
(``occupancy``, ``boundary_rays``), unit vectors from :mod:`jaxrov.grid`. Inputs may be
NumPy or JAX arrays (they are converted with ``np.asarray``); this module does not import
JAX and knows nothing of evaluation (:mod:`jaxrov.figures` draws evaluations with it). It never
calls ``plt.show()`` and works on the Agg backend.

Every artist it draws carries a ``gid`` (``"workspace"``, ``"obstacle"``,
``"obstacle_inflated"``, ``"grid_cell_occupied"``, ``"trajectory"``, ...), so tests and
users can find them.

The README's figures: ``python -m jaxrov.figures --out docs/figures`` (:mod:`jaxrov.figures`).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence

import matplotlib.pyplot as plt
import numpy as np
from matplotlib import animation, patches

from jaxrov import frames, grid, task
from jaxrov.task import CorridorConfig

FRAMES = ("ned", "image")

#: Marker style of each outcome code (see :data:`jaxrov.task.OUTCOME_NAMES`).
OUTCOME_STYLE = {
    task.RUNNING: dict(marker="o", color="0.4", label="running"),
    task.SUCCESS: dict(marker="*", color="tab:green", label="success"),
    task.COLLISION: dict(marker="X", color="tab:red", label="collision"),
    task.OUT_OF_AREA: dict(marker="v", color="tab:orange", label="out of area"),
    task.TIMEOUT: dict(marker="s", color="tab:gray", label="timeout"),
}

_COLOURS = ("tab:blue", "tab:purple", "tab:brown", "tab:olive", "tab:cyan", "tab:pink")


# ---- inputs -------------------------------------------------------------------------------


def _markers(ax, x, y, gid: str, **style):
    """Markers only (no connecting line) at ``x``, ``y``, tagged with ``gid`` so tests and
    callers can find the artist; returns the ``Line2D``."""
    (line,) = ax.plot(x, y, ls="none", **style)
    line.set_gid(gid)
    return line


def _check_config(config) -> CorridorConfig:
    if not isinstance(config, CorridorConfig):
        raise ValueError(
            f"config must be a jaxrov.task.CorridorConfig, got {type(config).__name__}"
        )
    return config


def _check_frame(frame: str) -> str:
    if frame not in FRAMES:
        raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")
    return frame


def _field(layout, name):
    if isinstance(layout, Mapping):
        if name not in layout:
            raise ValueError(
                f"layout has no field {name!r}; expected start_pos_ned, "
                "start_heading_rad, obstacles_ned, obstacle_radii_m"
            )
        return layout[name]
    if not hasattr(layout, name):
        raise ValueError(
            f"layout ({type(layout).__name__}) has no field {name!r}; expected "
            "start_pos_ned, start_heading_rad, obstacles_ned, obstacle_radii_m"
        )
    return getattr(layout, name)


def layout_arrays(layout, index: int | None = None) -> dict:
    """The fields of one layout as validated NumPy arrays.

    ``layout``: a :class:`jaxrov.env.Layout`, any object or mapping with the fields
    ``start_pos_ned`` ``(2,)``, ``start_heading_rad`` ``()``, ``obstacles_ned`` ``(N, 2)``,
    ``obstacle_radii_m`` ``(N,)`` (NED metres, radians; true radii). A batched layout (a
    leading axis on every field, as ``env.layouts`` returns) needs ``index``.

    Returns a dict of float64 arrays with those four keys. Raises ``ValueError`` on a
    missing field, a wrong shape or non-finite values.
    """
    names = ("start_pos_ned", "start_heading_rad", "obstacles_ned", "obstacle_radii_m")
    arrs = {n: np.asarray(_field(layout, n), dtype=np.float64) for n in names}
    batched = arrs["obstacles_ned"].ndim == 3
    if batched:
        size = arrs["obstacles_ned"].shape[0]
        if index is None:
            raise ValueError(f"layout is a batch of {size} layouts: pass index=i to pick one")
        if not -size <= index < size:
            raise ValueError(f"layout index {index} out of range for a batch of {size}")
        try:
            arrs = {n: a[index] for n, a in arrs.items()}
        except IndexError as e:
            raise ValueError(f"batched layout fields disagree in their leading axis: {e}") from None
    elif index is not None and index != 0:
        raise ValueError(f"layout is a single layout; index {index} is out of range")
    obstacles, radii = arrs["obstacles_ned"], arrs["obstacle_radii_m"]
    if arrs["start_pos_ned"].shape != (2,):
        raise ValueError(f"start_pos_ned must have shape (2,), got {arrs['start_pos_ned'].shape}")
    if arrs["start_heading_rad"].shape != ():
        raise ValueError(
            f"start_heading_rad must be a scalar, got shape {arrs['start_heading_rad'].shape}"
        )
    if obstacles.ndim != 2 or obstacles.shape[-1] != 2:
        raise ValueError(f"obstacles_ned must have shape (N, 2), got {obstacles.shape}")
    if radii.shape != obstacles.shape[:1]:
        raise ValueError(
            f"obstacle_radii_m must have shape ({obstacles.shape[0]},) to match "
            f"obstacles_ned {obstacles.shape}, got {radii.shape}"
        )
    for n, a in arrs.items():
        if not np.all(np.isfinite(a)):
            raise ValueError(f"layout field {n} has non-finite values")
    if np.any(radii < 0):
        raise ValueError("obstacle_radii_m must be >= 0")
    return arrs


def _check_pose(pos_ned, heading_rad):
    pos = np.asarray(pos_ned, dtype=np.float64)
    heading = np.asarray(heading_rad, dtype=np.float64)
    if pos.shape != (2,):
        raise ValueError(f"pos_ned must have shape (2,) (north, east metres), got {pos.shape}")
    if heading.shape != ():
        raise ValueError(f"heading_rad must be a scalar, got shape {heading.shape}")
    if not (np.all(np.isfinite(pos)) and np.isfinite(heading)):
        raise ValueError("pos_ned and heading_rad must be finite")
    return pos, heading


def _check_path(positions_ned, name="positions_ned") -> np.ndarray:
    p = np.asarray(positions_ned, dtype=np.float64)
    if p.ndim != 2 or p.shape[-1] != 2 or p.shape[0] < 1:
        raise ValueError(
            f"{name} must have shape (T, 2) with T >= 1 (north, east metres), got {p.shape}"
        )
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name} has non-finite values")
    return p


def _outcome_code(outcome) -> int:
    if isinstance(outcome, str):
        key = outcome.strip().lower().replace(" ", "_")
        if key not in task.OUTCOME_NAMES:
            raise ValueError(f"unknown outcome {outcome!r}; expected one of {task.OUTCOME_NAMES}")
        return task.OUTCOME_NAMES.index(key)
    code = int(np.asarray(outcome))
    if code not in OUTCOME_STYLE:
        raise ValueError(f"unknown outcome code {code}; expected 0..{len(task.OUTCOME_NAMES) - 1}")
    return code


# ---- frames -------------------------------------------------------------------------------
def to_plot(points_ned, frame: str = "ned") -> np.ndarray:
    """NED points ``(..., 2)`` -> plot coordinates ``(..., 2)``.

    ``frame="ned"``: (east y_NED, north x_NED). ``frame="image"``: the paper's image frame
    (x_img, y_img) from :func:`jaxrov.frames.ned_to_image` (drawn with the vertical axis
    inverted, so both give the same picture)."""
    img = frames.ned_to_image(np.asarray(points_ned, dtype=np.float64))
    if _check_frame(frame) == "image":
        return img
    return np.stack([img[..., 0], -img[..., 1]], axis=-1)


def _label_axes(ax, frame: str, title: str | None = None):
    if ax.get_xlabel() == "":  # composing figures on one ax: label once
        if frame == "ned":
            ax.set_xlabel("east  y_NED [m]")
            ax.set_ylabel("north  x_NED [m]")
        else:
            ax.set_xlabel("x_img = y_NED [m]")
            ax.set_ylabel("y_img = -x_NED [m]")
            if not ax.yaxis_inverted():
                ax.invert_yaxis()
    ax.set_aspect("equal", adjustable="box")
    if title is not None:
        ax.set_title(title)


def _new_ax(ax, figsize=(7.0, 6.0)):
    if ax is not None:
        return ax
    _, ax = plt.subplots(figsize=figsize, layout="constrained")
    return ax


def heading_arrow(ax, pos_ned, heading_rad, frame, length_m=1.5, color="k", gid="heading"):
    tip = pos_ned + length_m * grid.unit_vectors(np.asarray(heading_rad))
    (x0, y0), (x1, y1) = to_plot(pos_ned, frame), to_plot(tip, frame)
    arrow = patches.FancyArrowPatch(
        (x0, y0), (x1, y1), arrowstyle="-|>", mutation_scale=12, color=color, lw=1.5, zorder=6
    )
    arrow.set_gid(gid)
    ax.add_patch(arrow)
    return arrow


# ---- layout -------------------------------------------------------------------------------
def plot_layout(
    config: CorridorConfig,
    layout,
    ax=None,
    *,
    index: int | None = None,
    frame: str = "ned",
    show_inflated: bool = True,
    show_start: bool = True,
    legend: bool = True,
    title: str | None = None,
):
    """Draw the workspace, entry side, exit gate, goal, obstacles and start of a layout.

    ``layout``: see :func:`layout_arrays` (``index`` picks one of a batch). Obstacles are
    filled discs of their true radius (gid ``"obstacle"``), with a dashed outline of the
    radius inflated by ``config.safety_radius_m`` (gid ``"obstacle_inflated"``): the
    vehicle's centre must stay outside it. Returns the ``Axes``.
    """
    config = _check_config(config)
    frame = _check_frame(frame)
    lay = layout_arrays(layout, index)
    ax = _new_ax(ax)

    ws = to_plot(config.workspace, frame)
    quad = patches.Polygon(
        ws,
        closed=True,
        fill=True,
        facecolor="#eef5fb",
        edgecolor="k",
        lw=1.2,
        zorder=0,
        label="workspace",
    )
    quad.set_gid("workspace")
    ax.add_patch(quad)
    entry = to_plot(config.entry_side, frame)
    (line,) = ax.plot(
        entry[:, 0],
        entry[:, 1],
        color="tab:blue",
        lw=4,
        alpha=0.6,
        solid_capstyle="butt",
        zorder=1,
        label="entry side",
    )
    line.set_gid("entry_side")
    gate = to_plot(config.gate, frame)
    (line,) = ax.plot(
        gate[:, 0],
        gate[:, 1],
        color="tab:green",
        lw=5,
        solid_capstyle="butt",
        zorder=1,
        label=f"exit gate ({config.gate_width_m:g} m)",
    )
    line.set_gid("gate")
    g = to_plot(config.goal, frame)
    _markers(
        ax,
        [g[0]],
        [g[1]],
        "goal",
        marker="*",
        ms=14,
        color="tab:green",
        mec="k",
        zorder=5,
        label="goal g",
    )

    r_safe = config.safety_radius_m
    for i, (c, r) in enumerate(zip(lay["obstacles_ned"], lay["obstacle_radii_m"], strict=True)):
        xy = to_plot(c, frame)
        disc = patches.Circle(
            xy,
            r,
            facecolor="0.35",
            edgecolor="0.15",
            zorder=2,
            label="obstacle" if i == 0 else None,
        )
        disc.set_gid("obstacle")
        ax.add_patch(disc)
        if show_inflated and r_safe > 0:
            ring = patches.Circle(
                xy,
                r + r_safe,
                fill=False,
                edgecolor="tab:red",
                ls="--",
                lw=0.9,
                zorder=2,
                label=f"+ safety radius {r_safe:g} m" if i == 0 else None,
            )
            ring.set_gid("obstacle_inflated")
            ax.add_patch(ring)

    if show_start:
        s = to_plot(lay["start_pos_ned"], frame)
        _markers(ax, [s[0]], [s[1]], "start", marker="o", ms=7, color="k", zorder=6, label="start")
        heading_arrow(ax, lay["start_pos_ned"], lay["start_heading_rad"], frame)

    lo, hi = ws.min(0), ws.max(0)
    pad = 0.06 * float(np.max(hi - lo))
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ylim = (lo[1] - pad, hi[1] + pad)
    ax.set_ylim(*(ylim[::-1] if frame == "image" else ylim))
    _label_axes(ax, frame, title)
    if legend:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    return ax


# ---- observation --------------------------------------------------------------------------
def split_observation(config: CorridorConfig, obs) -> dict:
    """Split an observation vector ``(observation_size,)`` into its parts (task.observe's
    layout): ``o1`` ``(2,)`` goal cues, ``o2`` ``(S, J, K)`` occupancy grid, ``o3`` ``(q,)``
    normalised ray lengths; with ``config.path_field_resolution_m`` > 0 also ``o4``
    ``(A,)`` the path cues (:func:`jaxrov.task.path_cues`)."""
    config = _check_config(config)
    o = np.asarray(obs, dtype=np.float64)
    if o.shape != (config.observation_size,):
        raise ValueError(
            f"observation must have shape ({config.observation_size},) for this "
            f"config, got {o.shape}"
        )
    n_grid = int(np.prod(config.grid_shape))
    end = 2 + n_grid + len(config.ray_angles_rad)
    out = {
        "o1": o[:2],
        "o2": o[2 : 2 + n_grid].reshape(config.grid_shape),
        "o3": o[2 + n_grid : end],
    }
    if config.path_field_resolution_m > 0:
        out["o4"] = o[end:]
    return out


def plot_observation(
    config: CorridorConfig,
    pos_ned,
    heading_rad,
    obstacles_ned=None,
    radii_m=None,
    ax=None,
    *,
    obs=None,
    frame: str = "ned",
    show_directions: bool = True,
    show_goal_line: bool = True,
):
    """Draw the occupancy grid cells and boundary rays seen from a pose, as the paper does.

    ``pos_ned`` ``(2,)`` NED metres, ``heading_rad`` ``()``; ``obstacles_ned`` ``(N, 2)``
    and ``radii_m`` ``(N,)`` true radii. The grid and rays are computed with
    :func:`jaxrov.task.occupancy` / :func:`jaxrov.task.boundary_rays`, unless ``obs`` (an
    observation vector, e.g. a noisy one from the environment) is given: then they are
    decoded from it and obstacles are not needed.

    Cells sit at ``pos + s d_j (cos, sin)(heading + alpha_k)``: occupied ones are red
    squares (gid ``"grid_cell_occupied"``), free ones small open circles
    (``"grid_cell_free"``). Rays (gid ``"ray"``) end where they meet the workspace
    boundary (dot) or at ``ray_max_m`` (no dot). Draw :func:`plot_layout` first on the
    same ``ax`` to see the obstacles. Returns the ``Axes``.
    """
    config = _check_config(config)
    frame = _check_frame(frame)
    pos, heading = _check_pose(pos_ned, heading_rad)
    if obs is not None:
        parts = split_observation(config, obs)
        occ, rho = parts["o2"], parts["o3"]
    else:
        if obstacles_ned is None or radii_m is None:
            raise ValueError("pass obstacles_ned and radii_m (or an observation vector obs=)")
        arrs = layout_arrays(
            {
                "start_pos_ned": pos,
                "start_heading_rad": heading,
                "obstacles_ned": obstacles_ned,
                "obstacle_radii_m": radii_m,
            }
        )
        occ = task.occupancy(
            config,
            pos.astype(np.float32),
            heading.astype(np.float32),
            arrs["obstacles_ned"].astype(np.float32),
            arrs["obstacle_radii_m"].astype(np.float32),
        )
        rho = task.boundary_rays(config, pos.astype(np.float32), heading.astype(np.float32))
    ax = _new_ax(ax)
    p0 = to_plot(pos, frame)

    # Grid cells: (S, J, K) positions along each direction at each detection distance.
    dirs = heading + np.asarray(config.grid_directions_rad)  # (K,)
    u = grid.unit_vectors(dirs)  # (K, 2) NED
    dists = (
        np.asarray(config.grid_speed_scales)[:, None] * np.asarray(config.grid_distances_m)[None, :]
    )  # (S, J)
    cells = pos + dists[..., None, None] * u  # (S, J, K, 2)
    cells_xy = to_plot(cells.reshape(-1, 2), frame)
    occupied = np.asarray(occ).reshape(-1) > 0.5
    if show_directions:
        far = to_plot(pos + dists.max() * u, frame)
        for k, (x, y) in enumerate(far):
            (line,) = ax.plot(
                [p0[0], x],
                [p0[1], y],
                color="tab:purple",
                lw=0.6,
                alpha=0.5,
                zorder=3,
                label="grid directions alpha_k" if k == 0 else None,
            )
            line.set_gid("grid_direction")
    _markers(
        ax,
        cells_xy[~occupied, 0],
        cells_xy[~occupied, 1],
        "grid_cell_free",
        marker="o",
        ms=3.5,
        mfc="none",
        mec="tab:purple",
        mew=0.7,
        zorder=4,
        label="free cell",
    )
    _markers(
        ax,
        cells_xy[occupied, 0],
        cells_xy[occupied, 1],
        "grid_cell_occupied",
        marker="s",
        ms=5,
        color="tab:red",
        mec="k",
        mew=0.5,
        zorder=4,
        label="occupied cell O_jk = 1",
    )

    # Boundary rays, cut at the boundary (rho < 1) or at their maximum length.
    angles = heading + np.asarray(config.ray_angles_rad)
    lengths = np.asarray(rho, dtype=np.float64) * config.ray_max_m
    ends = pos + lengths[:, None] * grid.unit_vectors(angles)
    ends_xy = to_plot(ends, frame)
    for i, (x, y) in enumerate(ends_xy):
        (line,) = ax.plot(
            [p0[0], x],
            [p0[1], y],
            color="tab:cyan",
            lw=1.0,
            zorder=3,
            label="boundary rays r_l" if i == 0 else None,
        )
        line.set_gid("ray")
    cut = lengths < config.ray_max_m - 1e-6
    _markers(
        ax,
        ends_xy[cut, 0],
        ends_xy[cut, 1],
        "ray_hit",
        marker="o",
        ms=4,
        color="tab:cyan",
        mec="k",
        mew=0.5,
        zorder=4,
        label="ray meets boundary",
    )

    if show_goal_line:
        g = to_plot(config.goal, frame)
        (line,) = ax.plot(
            [p0[0], g[0]],
            [p0[1], g[1]],
            color="tab:green",
            lw=0.8,
            ls=":",
            zorder=3,
            label="to goal (o1)",
        )
        line.set_gid("goal_line")
    _markers(ax, [p0[0]], [p0[1]], "vehicle", marker="o", ms=7, color="k", zorder=6)
    heading_arrow(ax, pos, heading, frame, gid="vehicle_heading")
    _label_axes(ax, frame)
    return ax


def plot_observation_vector(config: CorridorConfig, obs, axes=None):
    """The observation as the policy receives it: ``o1`` (bars), ``o2`` (the ``J x K``
    grid as an image, rows = detection distance, columns = direction; one panel per speed
    scale) and ``o3`` (bars). ``axes``: a sequence of ``2 + S`` Axes, or None to make a
    figure. Returns the list of Axes."""
    parts = split_observation(config, obs)
    n_speed = config.grid_shape[0]
    if axes is None:
        fig, axes = plt.subplots(
            1,
            2 + n_speed,
            figsize=(3.0 * (2 + n_speed), 2.8),
            layout="constrained",
            gridspec_kw={"width_ratios": [0.5] + [1.2] * n_speed + [1.2]},
        )
    axes = list(np.ravel(axes))
    if len(axes) != 2 + n_speed:
        raise ValueError(
            f"need {2 + n_speed} axes (o1, {n_speed} grid panel(s), o3), got {len(axes)}"
        )
    a1, a3 = axes[0], axes[-1]
    a1.bar([0, 1], parts["o1"], color=["tab:green", "tab:olive"])
    a1.set_xticks([0, 1], ["d_goal\n/d_max", "|err|\n/pi"])
    a1.set_ylim(0, 1)
    a1.set_title("o1 goal cues")
    deg = np.degrees(np.asarray(config.grid_directions_rad))
    for s in range(n_speed):
        a2 = axes[1 + s]
        a2.imshow(parts["o2"][s], origin="lower", cmap="Reds", vmin=0, vmax=1, aspect="auto")
        a2.set_xticks(range(len(deg)), [f"{d:+.0f}" for d in deg], fontsize=7)
        a2.set_yticks(
            range(len(config.grid_distances_m)),
            [f"{d * config.grid_speed_scales[s]:g}" for d in config.grid_distances_m],
            fontsize=7,
        )
        a2.set_xlabel("direction alpha_k [deg, + = starboard]")
        a2.set_ylabel("distance d_j [m]")
        a2.set_title(
            "o2 occupancy grid"
            + (f" (speed x{config.grid_speed_scales[s]:g})" if n_speed > 1 else "")
        )
    ray_deg = np.degrees(np.asarray(config.ray_angles_rad))
    a3.bar(range(len(ray_deg)), parts["o3"], color="tab:cyan")
    a3.set_xticks(range(len(ray_deg)), [f"{d:.0f}" for d in ray_deg], fontsize=7, rotation=90)
    a3.set_ylim(0, 1.05)
    a3.set_xlabel("ray angle from heading [deg]")
    a3.set_title("o3 rays / ray_max")
    return axes


# ---- trajectories -------------------------------------------------------------------------
def plot_trajectories(
    config: CorridorConfig,
    layout,
    trajectories,
    ax=None,
    *,
    outcomes=None,
    index: int | None = None,
    frame: str = "ned",
    colors: Sequence[str] | None = None,
    layout_kwargs: dict | None = None,
    title: str | None = None,
    legend: str | None = "below",
):
    """Several controllers' paths on one layout, each ended by its outcome marker.

    ``trajectories``: ``{name: positions (T_i, 2) NED metres}`` (a single array is named
    ``"trajectory"``), positions from the start to the last position reached.
    ``outcomes``: ``{name: code or name}`` (:data:`jaxrov.task.OUTCOME_NAMES`); missing
    ones get no outcome marker. Lines have gid ``"trajectory"`` (label ``name: outcome``),
    outcome markers gid ``"outcome"``. ``legend``: ``"below"`` (default) or ``"right"`` of
    the axes, listing the trajectories only (:func:`plot_layout` explains the rest), or
    None. Returns the ``Axes``.
    """
    config = _check_config(config)
    if legend not in ("below", "right", None):
        raise ValueError(f"legend must be 'below', 'right' or None, got {legend!r}")
    if not isinstance(trajectories, Mapping):
        trajectories = {"trajectory": trajectories}
    if len(trajectories) == 0:
        raise ValueError("trajectories is empty: pass {name: (T, 2) positions}")
    outcomes = dict(outcomes or {})
    unknown = sorted(set(outcomes) - set(trajectories))
    if unknown:
        raise ValueError(
            f"outcomes for unknown trajectories {unknown}; names: {list(trajectories)}"
        )
    paths = {name: _check_path(p, f"trajectories[{name!r}]") for name, p in trajectories.items()}
    codes = {name: _outcome_code(o) for name, o in outcomes.items()}
    colors = list(colors) if colors is not None else list(_COLOURS)
    ax = _new_ax(ax, figsize=(5.6, 7.0))
    ax = plot_layout(
        config, layout, ax, index=index, frame=frame, legend=False, **(layout_kwargs or {})
    )
    for i, (name, p) in enumerate(paths.items()):
        xy = to_plot(p, frame)
        colour = colors[i % len(colors)]
        label = name
        if name in codes:
            label = f"{name}: {OUTCOME_STYLE[codes[name]]['label']} ({len(p) - 1} steps)"
        (line,) = ax.plot(
            xy[:, 0], xy[:, 1], color=colour, lw=1.8, marker=".", ms=4, zorder=7, label=label
        )
        line.set_gid("trajectory")
        if name in codes:
            style = OUTCOME_STYLE[codes[name]]
            _markers(
                ax,
                [xy[-1, 0]],
                [xy[-1, 1]],
                "outcome",
                marker=style["marker"],
                ms=13,
                color=style["color"],
                mec=colour,
                mew=1.5,
                zorder=8,
            )
    _label_axes(ax, frame, title)
    if legend is not None:
        lines = [a for a in ax.lines if a.get_gid() == "trajectory"]
        where = (
            dict(loc="upper center", bbox_to_anchor=(0.5, -0.11))
            if legend == "below"
            else dict(loc="upper left", bbox_to_anchor=(1.01, 1.0))
        )
        ax.legend(handles=lines, fontsize=8, frameon=False, **where)
    return ax


class _PalettePillowWriter(animation.PillowWriter):
    """matplotlib's PillowWriter, with every frame reduced to one shared palette of at
    most ``colors`` colours, without dithering. Line art has few colours; dithered
    anti-aliasing is what makes a default GIF large (3-4x here), and a shared palette
    keeps colours steady from frame to frame."""

    def __init__(self, *args, colors: int = 96, **kwargs):
        super().__init__(*args, **kwargs)
        self.colors = colors

    def finish(self):
        from PIL import Image

        frames = [f.convert("RGB") for f in self._frames]
        # One palette from a strip of up to 8 frames spread over the episode, so colours
        # that appear only in some frames (rays, cells, the outcome marker) keep theirs.
        picks = [
            frames[i] for i in np.linspace(0, len(frames) - 1, min(8, len(frames))).astype(int)
        ]
        w, h = picks[0].size
        strip = Image.new("RGB", (w * len(picks), h))
        for i, f in enumerate(picks):
            strip.paste(f, (i * w, 0))
        palette = strip.quantize(self.colors, method=Image.Quantize.MEDIANCUT)
        self._frames = [f.quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]
        self._frames[0].save(
            self.outfile,
            save_all=True,
            append_images=self._frames[1:],
            duration=int(1000 / self.fps),
            loop=0,
            optimize=True,
        )


def headings_from_path(positions_ned, start_heading_rad) -> np.ndarray:
    """Headings ``(T,)`` radians along a recorded path ``(T, 2)`` (NED metres).

    A decision turns first, then advances along the new heading (:func:`jaxrov.task.move`),
    so without a drift current the heading after step ``t`` is the direction of the move
    ``p[t-1] -> p[t]``; ``headings[0]`` is the start heading. With a current the recorded
    moves include the drift and these are course-over-ground angles instead. A zero-length
    move (a frozen, finished episode) keeps the previous heading."""
    p = _check_path(positions_ned)
    h0 = np.asarray(start_heading_rad, dtype=np.float64)
    if h0.shape != ():
        raise ValueError(f"start_heading_rad must be a scalar, got shape {h0.shape}")
    d = np.diff(p, axis=0)
    moved = np.linalg.norm(d, axis=-1) > 1e-9
    out = np.empty(len(p))
    out[0] = h0
    for t in range(1, len(p)):
        out[t] = np.arctan2(d[t - 1, 1], d[t - 1, 0]) if moved[t - 1] else out[t - 1]
    return out


def animate_episode(
    config: CorridorConfig,
    layout,
    positions_ned,
    headings_rad,
    path,
    *,
    outcome=None,
    index: int | None = None,
    frame: str = "ned",
    show_observation: bool = True,
    fps: float = 4.0,
    dpi: int = 60,
    figsize=(4.8, 5.2),
    title: str | None = None,
) -> str:
    """Write an animated GIF of one episode and return its path.

    ``positions_ned`` ``(T, 2)`` and ``headings_rad`` ``(T,)``: the poses from the start
    to the last one reached (``T - 1`` decisions). Each frame shows the trail so far and,
    with ``show_observation``, the grid cells and rays the vehicle sees there (computed
    from the layout's obstacles by :func:`plot_observation`). ``outcome`` (code or name)
    is written in the last frame's title.
    """
    config = _check_config(config)
    frame = _check_frame(frame)
    lay = layout_arrays(layout, index)
    pos = _check_path(positions_ned)
    head = np.asarray(headings_rad, dtype=np.float64)
    if head.shape != pos.shape[:1]:
        raise ValueError(
            f"headings_rad must have shape ({pos.shape[0]},) to match "
            f"positions_ned {pos.shape}, got {head.shape}"
        )
    if not np.all(np.isfinite(head)):
        raise ValueError("headings_rad has non-finite values")
    if not fps > 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    code = None if outcome is None else _outcome_code(outcome)
    path = os.fspath(path)
    if not path.lower().endswith(".gif"):
        raise ValueError(f"animation path must end in .gif, got {path!r}")
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        raise ValueError(f"directory {parent!r} does not exist")

    fig, ax = plt.subplots(figsize=figsize, layout="constrained")
    plot_layout(config, lay, ax, frame=frame, legend=False)
    base = len(ax.lines), len(ax.patches)
    trail_xy = to_plot(pos, frame)
    name = title or "episode"

    def draw(t):
        # Remove what the previous frame added on top of the static layout.
        for artist in ax.lines[base[0] :] + ax.patches[base[1] :]:
            artist.remove()
        if show_observation:
            plot_observation(
                config,
                pos[t],
                head[t],
                lay["obstacles_ned"],
                lay["obstacle_radii_m"],
                ax,
                frame=frame,
                show_goal_line=False,
            )
        else:
            heading_arrow(ax, pos[t], head[t], frame, gid="vehicle_heading")
        (trail,) = ax.plot(
            trail_xy[: t + 1, 0], trail_xy[: t + 1, 1], color="tab:blue", lw=1.8, zorder=7
        )
        trail.set_gid("trajectory")
        label = f"{name}: step {t}/{len(pos) - 1}"
        if t == len(pos) - 1 and code is not None:
            style = OUTCOME_STYLE[code]
            _markers(
                ax,
                [trail_xy[-1, 0]],
                [trail_xy[-1, 1]],
                "outcome",
                ms=14,
                marker=style["marker"],
                color=style["color"],
                mec="k",
                zorder=8,
            )
            label += f" - {style['label']}"
        ax.set_title(label, fontsize=9)
        return []

    # Hold the last frame a little so the outcome can be read.
    frame_ids = list(range(len(pos))) + [len(pos) - 1] * int(round(fps))
    anim = animation.FuncAnimation(fig, draw, frames=frame_ids, blit=False, repeat=False)
    try:
        anim.save(path, writer=_PalettePillowWriter(fps=fps), dpi=dpi)
    finally:
        plt.close(fig)
    return path
