"""Tests of jaxrov.render: the right artists in the right places, files written, bad input
refused. Layouts are built by hand with NumPy (render must not need JAX)."""

import subprocess
import sys

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pytest
from PIL import Image

from jaxrov import frames, render, task
from jaxrov.cli import figures as cli_figures
from jaxrov.task import CorridorConfig

CONFIG = CorridorConfig()


class HandLayout:
    """A Layout-like object with plain NumPy fields (no JAX)."""

    def __init__(self, obstacles, radii, start=(1.0, 10.0), heading=0.0):
        self.start_pos_ned = np.asarray(start, np.float32)
        self.start_heading_rad = np.float32(heading)
        self.obstacles_ned = np.asarray(obstacles, np.float32)
        self.obstacle_radii_m = np.asarray(radii, np.float32)


# One obstacle dead ahead (north) of the start, two off to the sides.
LAYOUT = HandLayout([[6.0, 10.0], [12.0, 4.0], [18.0, 15.0]], [1.0, 1.5, 0.8])


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def by_gid(ax, gid, kind="patches"):
    return [a for a in getattr(ax, kind) if a.get_gid() == gid]


def straight_run(config, layout, action, steps):
    """Positions/headings of a constant action from the layout's start, with the outcome,
    using the task's own rules."""
    pos = np.asarray(layout.start_pos_ned, np.float32)
    head = np.float32(layout.start_heading_rad)
    ps, hs, outcome = [pos], [head], task.RUNNING
    for _ in range(steps):
        new, head = task.move(config, pos, head, np.float32(config.action_angles_rad[action]))
        outcome = int(
            task.classify(config, pos, new, layout.obstacles_ned, layout.obstacle_radii_m)
        )
        pos = new
        ps.append(pos)
        hs.append(head)
        if outcome != task.RUNNING:
            break
    return np.stack(ps), np.asarray(hs), outcome


def test_layout_artists_and_frame():
    ax = render.plot_layout(CONFIG, LAYOUT)
    assert len(by_gid(ax, "obstacle")) == 3
    inflated = by_gid(ax, "obstacle_inflated")
    assert len(inflated) == 3
    # Inflated outline = true radius + safety radius, centred where frames.ned_to_image puts it.
    radii = sorted(c.get_radius() for c in inflated)
    np.testing.assert_allclose(
        radii, np.sort(LAYOUT.obstacle_radii_m) + CONFIG.safety_radius_m, rtol=1e-6
    )
    disc = by_gid(ax, "obstacle")[0]
    img = frames.ned_to_image(LAYOUT.obstacles_ned[0].astype(np.float64))
    np.testing.assert_allclose(disc.center, (img[0], -img[1]))  # (east, north)
    assert len(by_gid(ax, "workspace")) == 1
    (gate,) = by_gid(ax, "gate", "lines")
    np.testing.assert_allclose(
        np.c_[gate.get_xdata(), gate.get_ydata()], CONFIG.gate[:, ::-1], atol=1e-6
    )  # (east, north) plot axes
    assert "east" in ax.get_xlabel() and "[m]" in ax.get_xlabel()
    assert "north" in ax.get_ylabel() and "[m]" in ax.get_ylabel()


def test_image_frame_is_the_same_picture_relabelled():
    ax = render.plot_layout(CONFIG, LAYOUT, frame="image")
    assert ax.yaxis_inverted()
    assert "x_img" in ax.get_xlabel() and "y_img" in ax.get_ylabel()
    disc = by_gid(ax, "obstacle")[0]
    np.testing.assert_allclose(
        disc.center, frames.ned_to_image(LAYOUT.obstacles_ned[0].astype(float))
    )


def test_show_inflated_off_and_batched_layout():
    batch = {
        "start_pos_ned": np.stack([LAYOUT.start_pos_ned] * 2),
        "start_heading_rad": np.zeros(2),
        "obstacles_ned": np.stack([LAYOUT.obstacles_ned, LAYOUT.obstacles_ned + 1.0]),
        "obstacle_radii_m": np.stack([LAYOUT.obstacle_radii_m] * 2),
    }
    ax = render.plot_layout(CONFIG, batch, index=1, show_inflated=False)
    assert len(by_gid(ax, "obstacle")) == 3 and not by_gid(ax, "obstacle_inflated")
    np.testing.assert_allclose(by_gid(ax, "obstacle")[0].center, (11.0, 7.0))
    with pytest.raises(ValueError, match="index"):
        render.plot_layout(CONFIG, batch)


def test_observation_cells_match_task_occupancy():
    pos, head = LAYOUT.start_pos_ned, LAYOUT.start_heading_rad
    ax = render.plot_observation(CONFIG, pos, head, LAYOUT.obstacles_ned, LAYOUT.obstacle_radii_m)
    occ = task.occupancy(CONFIG, pos, head, LAYOUT.obstacles_ned, LAYOUT.obstacle_radii_m)
    (hit,) = by_gid(ax, "grid_cell_occupied", "lines")
    (free,) = by_gid(ax, "grid_cell_free", "lines")
    assert len(hit.get_xdata()) == int(occ.sum()) > 0
    assert len(hit.get_xdata()) + len(free.get_xdata()) == occ.size == 70
    # The obstacle dead ahead, centre 5 m from the start (inflated radius 1.5 m): straight
    # ahead is occupied from 3.5 m travel, i.e. cells d_j >= 4 m -> 7 cells on the heading
    # line (east == 10), at north 1 + d_j.
    on_axis = np.isclose(hit.get_xdata(), 10.0)
    np.testing.assert_allclose(np.sort(hit.get_ydata()[on_axis]), 1.0 + np.arange(4, 11))
    assert len(by_gid(ax, "grid_direction", "lines")) == len(CONFIG.grid_directions_rad)


def test_observation_rays_end_on_the_boundary():
    pos, head = np.array([1.0, 10.0]), 0.0
    ax = render.plot_observation(CONFIG, pos, head, LAYOUT.obstacles_ned, LAYOUT.obstacle_radii_m)
    rays = by_gid(ax, "ray", "lines")
    assert len(rays) == len(CONFIG.ray_angles_rad) == 12
    # Ray 6 points backwards (180 deg): it meets the entry side (north = 0) after 1 m.
    back = rays[6]
    np.testing.assert_allclose([back.get_xdata()[1], back.get_ydata()[1]], [10.0, 0.0], atol=1e-5)
    # Ray 0 points ahead: the boundary is 24 m away, so it stops at ray_max (10 m).
    np.testing.assert_allclose(rays[0].get_ydata()[1], 11.0, atol=1e-5)
    (dots,) = by_gid(ax, "ray_hit", "lines")
    expected = task.boundary_rays(CONFIG, pos.astype(np.float32), np.float32(head)) < 1.0
    assert len(dots.get_xdata()) == int(expected.sum())


def test_observation_decoded_from_vector_equals_computed():
    pos, head = LAYOUT.start_pos_ned, LAYOUT.start_heading_rad
    obs = task.observe(CONFIG, pos, head, LAYOUT.obstacles_ned, LAYOUT.obstacle_radii_m)
    a = render.plot_observation(CONFIG, pos, head, LAYOUT.obstacles_ned, LAYOUT.obstacle_radii_m)
    _, ax_b = plt.subplots()
    b = render.plot_observation(CONFIG, pos, head, ax=ax_b, obs=obs)
    for gid in ("grid_cell_occupied", "grid_cell_free", "ray_hit"):
        (la,), (lb,) = by_gid(a, gid, "lines"), by_gid(b, gid, "lines")
        np.testing.assert_allclose(la.get_xydata(), lb.get_xydata(), atol=1e-5)
    parts = render.split_observation(CONFIG, obs)
    assert parts["o2"].shape == CONFIG.grid_shape and parts["o3"].shape == (12,)
    axes = render.plot_observation_vector(CONFIG, obs)
    assert len(axes) == 3
    np.testing.assert_array_equal(axes[1].images[0].get_array(), parts["o2"][0])


def test_trajectories_lines_and_outcomes():
    ahead, ahead_h, ahead_out = straight_run(CONFIG, LAYOUT, 3, 30)
    assert ahead_out == task.COLLISION  # straight into the obstacle dead ahead
    right, _, right_out = straight_run(CONFIG, LAYOUT, 6, 30)
    ax = render.plot_trajectories(
        CONFIG,
        LAYOUT,
        {"ahead": ahead, "right": right},
        outcomes={"ahead": ahead_out, "right": right_out},
    )
    lines = by_gid(ax, "trajectory", "lines")
    assert [line.get_label().split(":")[0] for line in lines] == ["ahead", "right"]
    assert "collision" in lines[0].get_label()
    np.testing.assert_allclose(lines[0].get_xydata(), render.to_plot(ahead))
    # The legend names the controllers only (the layout's elements are not repeated).
    assert [t.get_text() for t in ax.get_legend().get_texts()] == [
        line.get_label() for line in lines
    ]
    markers = by_gid(ax, "outcome", "lines")
    assert len(markers) == 2
    assert markers[0].get_marker() == render.OUTCOME_STYLE[task.COLLISION]["marker"]
    # A single array and an outcome by name work too; no outcome -> no marker.
    ax2 = render.plot_trajectories(CONFIG, LAYOUT, ahead)
    assert len(by_gid(ax2, "trajectory", "lines")) == 1 and not by_gid(ax2, "outcome", "lines")
    render.plot_trajectories(CONFIG, LAYOUT, {"a": ahead}, outcomes={"a": "collision"})


def test_animation_writes_a_gif(tmp_path):
    pos, head, outcome = straight_run(CONFIG, LAYOUT, 3, 30)
    out = render.animate_episode(
        CONFIG, LAYOUT, pos, head, tmp_path / "ep.gif", outcome=outcome, fps=5
    )
    assert (tmp_path / "ep.gif").stat().st_size > 1000
    with Image.open(out) as im:
        assert im.format == "GIF"
        # One frame per pose (Pillow merges the repeated last frame, held for 1 s, into one
        # longer frame): 200 ms each, the last 1.2 s.
        assert im.n_frames == len(pos)
        durations = []
        for i in range(im.n_frames):
            im.seek(i)
            durations.append(im.info["duration"])
        assert durations[0] == 200 and durations[-1] == 1200
    assert not plt.get_fignums()  # the animation's figure is closed


@pytest.mark.parametrize(
    "bad, match",
    [
        (dict(obstacles_ned=np.zeros((3, 3))), "obstacles_ned"),
        (dict(obstacle_radii_m=np.ones(2)), "obstacle_radii_m"),
        (dict(start_pos_ned=np.zeros(3)), "start_pos_ned"),
        (dict(start_heading_rad=np.zeros(2)), "start_heading_rad"),
        (dict(obstacles_ned=np.full((3, 2), np.nan)), "non-finite"),
    ],
)
def test_bad_layouts_raise(bad, match):
    fields = dict(
        start_pos_ned=LAYOUT.start_pos_ned,
        start_heading_rad=0.0,
        obstacles_ned=LAYOUT.obstacles_ned,
        obstacle_radii_m=LAYOUT.obstacle_radii_m,
    )
    fields.update(bad)
    with pytest.raises(ValueError, match=match):
        render.plot_layout(CONFIG, fields)


def test_bad_inputs_raise(tmp_path):
    with pytest.raises(ValueError, match="no field"):
        render.plot_layout(CONFIG, {"start_pos_ned": np.zeros(2)})
    with pytest.raises(ValueError, match="CorridorConfig"):
        render.plot_layout({"gate_width_m": 8}, LAYOUT)
    with pytest.raises(ValueError, match="frame"):
        render.plot_layout(CONFIG, LAYOUT, frame="enu")
    with pytest.raises(ValueError, match=r"\(T, 2\)"):
        render.plot_trajectories(CONFIG, LAYOUT, {"a": np.zeros((5, 3))})
    with pytest.raises(ValueError, match="unknown outcome"):
        render.plot_trajectories(CONFIG, LAYOUT, {"a": np.zeros((5, 2))}, outcomes={"a": "crash"})
    with pytest.raises(ValueError, match="legend"):
        render.plot_trajectories(CONFIG, LAYOUT, {"a": np.zeros((5, 2))}, legend="left")
    with pytest.raises(ValueError, match="unknown trajectories"):
        render.plot_trajectories(CONFIG, LAYOUT, {"a": np.zeros((5, 2))}, outcomes={"b": 1})
    with pytest.raises(ValueError, match="observation must have shape"):
        render.plot_observation(CONFIG, np.zeros(2), 0.0, obs=np.zeros(80))
    with pytest.raises(ValueError, match="pos_ned"):
        render.plot_observation(
            CONFIG, np.zeros(3), 0.0, LAYOUT.obstacles_ned, LAYOUT.obstacle_radii_m
        )
    with pytest.raises(ValueError, match="headings_rad"):
        render.animate_episode(CONFIG, LAYOUT, np.zeros((4, 2)), np.zeros(3), tmp_path / "x.gif")
    with pytest.raises(ValueError, match=".gif"):
        render.animate_episode(CONFIG, LAYOUT, np.zeros((4, 2)), np.zeros(4), tmp_path / "x.mp4")
    with pytest.raises(ValueError, match="does not exist"):
        render.animate_episode(
            CONFIG, LAYOUT, np.zeros((4, 2)), np.zeros(4), tmp_path / "nope" / "x.gif"
        )


def test_render_does_not_import_jax():
    code = (
        "import sys, numpy as np, matplotlib; matplotlib.use('Agg');"
        "from jaxrov import render, task;"
        "L = dict(start_pos_ned=np.array([1., 10.]), start_heading_rad=0.,"
        " obstacles_ned=np.array([[6., 10.]]), obstacle_radii_m=np.array([1.]));"
        "ax = render.plot_layout(task.CorridorConfig(), L);"
        "render.plot_observation(task.CorridorConfig(), L['start_pos_ned'], 0.,"
        " L['obstacles_ned'], L['obstacle_radii_m'], ax);"
        "assert 'jax' not in sys.modules, 'render imported jax'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_cli_writes_readme_figure(tmp_path):
    out = tmp_path / "figs"
    assert cli_figures.main(["--out", str(out), "--dpi", "50"]) == 0
    png = out / "layout_observation.png"
    assert 0 < png.stat().st_size < 300_000
    with Image.open(png) as im:
        assert im.format == "PNG" and im.size[0] > 300
    with pytest.raises(SystemExit):
        cli_figures.main(["--index", "-1"])


def test_headings_from_path_recovers_the_task_headings():
    pos, head, _ = straight_run(CONFIG, LAYOUT, 5, 6)  # +30 deg per step
    got = render.headings_from_path(pos, LAYOUT.start_heading_rad)
    np.testing.assert_allclose(np.cos(got), np.cos(head), atol=1e-5)
    np.testing.assert_allclose(np.sin(got), np.sin(head), atol=1e-5)
    frozen = np.concatenate([pos, pos[-1:], pos[-1:]])  # a finished episode, frozen
    assert np.allclose(render.headings_from_path(frozen, 0.0)[-3:], got[-1])
    with pytest.raises(ValueError, match="scalar"):
        render.headings_from_path(pos, np.zeros(2))


@pytest.mark.slow
def test_cli_with_policy_writes_trajectories_and_gif(tmp_path):
    from jaxrov import export

    rng = np.random.default_rng(0)
    sizes = (CONFIG.observation_size, 16, CONFIG.num_actions)
    layers = [
        (rng.normal(0, 0.3, (a, b)), np.zeros(b))
        for a, b in zip(sizes[:-1], sizes[1:], strict=True)
    ]
    pol = export.save_policy(
        tmp_path / "policy.npz", layers, np.zeros(sizes[0]), np.ones(sizes[0]), CONFIG
    )
    out = tmp_path / "figs"
    assert (
        cli_figures.main(
            ["--out", str(out), "--policy", str(pol), "--dpi", "40", "--gif-dpi", "40"]
        )
        == 0
    )
    for name in ("layout_observation.png", "trajectories.png", "episode.gif"):
        assert 1000 < (out / name).stat().st_size < 300_000, name
    with Image.open(out / "episode.gif") as im:
        assert im.n_frames >= 2
    with pytest.raises(SystemExit):
        cli_figures.main(["--out", str(out), "--policy", str(tmp_path / "missing.npz")])
