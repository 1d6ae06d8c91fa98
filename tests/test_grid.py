"""Geometry kernels of jaxrov.grid against brute force, on edge cases, and NumPy vs JAX."""

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from matplotlib.path import Path

from jaxrov import grid

H = 2e-3  # brute-force sampling step along rays, metres
T_MAX = 20.0


def _rays(rng, b, r):
    ang = rng.uniform(-np.pi, np.pi, size=(b, r))
    return np.stack([np.cos(ang), np.sin(ang)], axis=-1)


def _brute_first_circle_hit(origin, direction, centres, radii):
    """First sampled t in [0, T_MAX] at which the point lies inside/on a circle (inf if none).
    origin (2,), direction (R, 2), centres (N, 2), radii (N,) -> (R,)."""
    t = np.arange(0.0, T_MAX + H / 2, H)
    pts = origin + t[None, :, None] * direction[:, None, :]  # (R, T, 2)
    d = np.linalg.norm(pts[:, :, None, :] - centres, axis=-1)  # (R, T, N)
    inside = np.any(d <= radii, axis=-1)
    first = np.argmax(inside, axis=-1)
    return np.where(inside.any(axis=-1), t[first], np.inf)


def _random_convex_quad(rng):
    while True:
        ang = np.sort(rng.uniform(0, 2 * np.pi, size=4))
        rad = rng.uniform(5.0, 12.0, size=4)
        quad = rng.uniform(-3, 3, size=2) + np.stack([rad * np.cos(ang), rad * np.sin(ang)], -1)
        if rng.uniform() < 0.5:
            quad = quad[::-1].copy()  # both orientations
        try:
            return grid.validate_convex_quadrilateral(quad)
        except ValueError:
            continue


# ---- ray / circle --------------------------------------------------------------------
def test_ray_circle_hit_matches_dense_sampling():
    rng = np.random.default_rng(0)
    n_hits = 0
    for _ in range(12):
        origin = rng.uniform(-5, 5, size=2)
        dirs = _rays(rng, 1, 16)[0]
        centres = rng.uniform(-12, 12, size=(6, 2))
        radii = rng.uniform(0.3, 2.5, size=6)
        got = grid.ray_circle_hit(origin, dirs, centres, radii)
        want = _brute_first_circle_hit(origin, dirs, centres, radii)
        assert got.shape == (16,)
        hit = np.isfinite(want)
        # The first sample inside comes at most one step after the true entry.
        assert np.all((want[hit] - got[hit] >= -1e-9) & (want[hit] - got[hit] <= H + 1e-9))
        # Misses: no sample inside, so the analytic hit (if any) is beyond the sampled range
        # or a graze thinner than the sampling can see.
        assert np.all(
            (got[~hit] > T_MAX - H)
            | np.isinf(got[~hit])
            | _grazes(origin, dirs[~hit], centres, radii)
        )
        n_hits += hit.sum()
    assert 40 < n_hits < 12 * 16  # both hits and misses were exercised


def _grazes(origin, dirs, centres, radii):
    """Whether each ray passes within 1e-3 m of tangency of some circle."""
    w = centres - origin
    along = dirs @ w.T  # (R, N)
    perp = np.sqrt(np.maximum(np.sum(w * w, -1) - along**2, 0.0))
    return np.any((np.abs(perp - radii) < 1e-3) & (along > 0), axis=-1)


def test_ray_circle_tangent_ray_counts_as_hit_and_near_miss_does_not():
    centre, r = np.array([[5.0, 1.0]]), np.array([1.0])
    north = np.array([[1.0, 0.0]])
    assert grid.ray_circle_hit(np.zeros(2), north, centre, r)[0] == pytest.approx(5.0, abs=1e-6)
    just_off = np.array([0.0, -1e-6])
    assert np.isinf(grid.ray_circle_hit(just_off, north, centre, r)[0])


def test_ray_circle_origin_inside_or_on_circle_is_zero_and_behind_is_miss():
    centres, radii = np.array([[0.5, 0.0]]), np.array([1.0])
    dirs = _rays(np.random.default_rng(1), 1, 8)[0]
    assert np.all(grid.ray_circle_hit(np.zeros(2), dirs, centres, radii) == 0.0)
    on = np.array([-0.5, 0.0])  # exactly on the boundary
    assert np.all(grid.ray_circle_hit(on, dirs, centres, radii) == 0.0)
    # A circle behind the origin is not hit by a ray pointing away from it.
    south = np.array([[-1.0, 0.0]])
    assert np.isinf(grid.ray_circle_hit(np.array([3.0, 0.0]), -south, centres, radii)[0])


def test_ray_circle_returns_nearest_of_several():
    centres = np.array([[10.0, 0.0], [4.0, 0.0], [7.0, 0.0]])
    radii = np.array([1.0, 0.5, 2.0])
    t = grid.ray_circle_hit(np.zeros(2), np.array([[1.0, 0.0]]), centres, radii)
    assert t[0] == pytest.approx(3.5)


def test_segment_circle_hit_matches_dense_sampling_and_catches_tunnelling():
    rng = np.random.default_rng(2)
    start = rng.uniform(-5, 5, size=(400, 2))
    end = start + rng.uniform(-3, 3, size=(400, 2))
    centres = rng.uniform(-6, 6, size=(400, 4, 2))
    radii = rng.uniform(0.05, 1.5, size=(400, 4))
    got = grid.segment_circle_hit(start, end, centres, radii)
    s = np.linspace(0.0, 1.0, 4001)
    pts = start[:, None] + s[None, :, None] * (end - start)[:, None]  # (B, S, 2)
    d = np.linalg.norm(pts[:, :, None] - centres[:, None], axis=-1) - radii[:, None]
    clear = d.min(axis=(1, 2))
    # Compare where the answer is not within sampling resolution of the boundary.
    certain = np.abs(clear) > 2e-3
    np.testing.assert_array_equal(got[certain], clear[certain] <= 0)
    assert got.any() and (~got).any()
    # Thin obstacle between two clear end points: a point check misses it, the sweep not.
    a, b = np.array([0.0, 0.0]), np.array([1.0, 0.0])
    c, r = np.array([[0.5, 0.0]]), np.array([0.1])
    assert grid.circle_clearance(a, c, r) > 0 and grid.circle_clearance(b, c, r) > 0
    assert bool(grid.segment_circle_hit(a, b, c, r))
    assert not bool(grid.segment_circle_hit(a, np.array([0.3, 0.0]), c, r))  # stops short


def test_circle_clearance_is_signed_distance():
    c = np.array([[0.0, 0.0], [10.0, 0.0]])
    r = np.array([1.0, 2.0])
    pts = np.array([[0.0, 3.0], [0.5, 0.0], [7.0, 0.0]])
    np.testing.assert_allclose(grid.circle_clearance(pts, c, r), [2.0, -0.5, 1.0])


# ---- polygons ------------------------------------------------------------------------
def _brute_first_boundary_crossing(origin, dirs, quad):
    """First sampled t at which the inside/outside status differs from that at the origin."""
    t = np.arange(0.0, T_MAX + H / 2, H)
    pts = origin + t[None, :, None] * dirs[:, None, :]
    path = Path(quad)
    inside = path.contains_points(pts.reshape(-1, 2)).reshape(pts.shape[:2])
    changed = inside != inside[:, :1]
    first = np.argmax(changed, axis=-1)
    return np.where(changed.any(-1), t[first], np.inf)


def test_ray_polygon_distance_matches_dense_sampling():
    rng = np.random.default_rng(3)
    n_inside = 0
    for _ in range(10):
        quad = _random_convex_quad(rng)
        origin = rng.uniform(-8, 8, size=2)
        n_inside += Path(quad).contains_point(origin)
        dirs = _rays(rng, 1, 24)[0]
        got = grid.ray_polygon_distance(origin, dirs, quad)
        want = _brute_first_boundary_crossing(origin, dirs, quad)
        hit = np.isfinite(want)
        np.testing.assert_allclose(got[hit], want[hit], atol=1.5 * H)
        assert np.all(np.isinf(got[~hit]) | (got[~hit] > T_MAX - H))
    assert 0 < n_inside < 10  # both origins inside and outside were exercised


def test_ray_polygon_edge_cases():
    rect = np.array([[0.0, 0.0], [0.0, 20.0], [25.0, 20.0], [25.0, 0.0]])
    north, east = np.array([1.0, 0.0]), np.array([0.0, 1.0])
    # Ray parallel to two sides (north from inside): hits the far side only.
    d = grid.ray_polygon_distance(
        np.array([5.0, 3.0]), np.stack([north, east, -north, -east]), rect
    )
    np.testing.assert_allclose(d, [20.0, 17.0, 5.0, 3.0])
    # Ray from a vertex: the vehicle is on the boundary, distance 0 in every direction,
    # including along a side and into the interior.
    for u in (north, east, np.array([np.sqrt(0.5), np.sqrt(0.5)]), -north):
        assert grid.ray_polygon_distance(np.zeros(2), u[None], rect)[0] == pytest.approx(
            0.0, abs=1e-9
        )
    # Ray along a side from its midpoint: the side itself is parallel (ignored), the far
    # vertex ends it.
    assert grid.ray_polygon_distance(np.array([10.0, 0.0]), north[None], rect)[0] == pytest.approx(
        15.0
    )
    # From outside pointing away: no crossing.
    assert np.isinf(grid.ray_polygon_distance(np.array([-1.0, 5.0]), -north[None], rect)[0])
    # Diagonal to the opposite corner passes through it.
    u = np.array([25.0, 20.0]) / np.hypot(25.0, 20.0)
    assert grid.ray_polygon_distance(np.zeros(2) + 1e-9, u[None], rect)[0] == pytest.approx(
        np.hypot(25, 20), abs=1e-6
    )


def test_point_in_convex_polygon_matches_brute_force():
    rng = np.random.default_rng(4)
    for _ in range(10):
        quad = _random_convex_quad(rng)
        pts = rng.uniform(-15, 15, size=(2000, 2))
        got = grid.point_in_convex_polygon(pts, quad)
        want = Path(quad).contains_points(pts)
        # Away from the boundary (matplotlib's on-edge answer is unspecified).
        e = np.roll(quad, -1, 0) - quad
        rel = pts[:, None] - quad[None]
        cross = e[None, :, 0] * rel[..., 1] - e[None, :, 1] * rel[..., 0]
        dist = np.abs(cross) / np.linalg.norm(e, axis=1)
        far = dist.min(axis=1) > 1e-6
        np.testing.assert_array_equal(got[far], want[far])
        assert want.any() and (~want).any()
    # On the boundary and at a vertex counts as inside.
    rect = np.array([[0.0, 0.0], [0.0, 2.0], [3.0, 2.0], [3.0, 0.0]])
    assert grid.point_in_convex_polygon(np.array([[0.0, 1.0], [3.0, 2.0], [1.5, 1.0]]), rect).all()
    assert not grid.point_in_convex_polygon(np.array([3.0 + 1e-6, 1.0]), rect)


def test_segments_intersect_and_progress():
    a, b = np.array([0.0, 0.0]), np.array([0.0, 4.0])
    p0 = np.array([[-1.0, 1.0], [-1.0, 5.0], [-1.0, 1.0], [1.0, 1.0], [-1.0, 0.0]])
    p1 = np.array([[1.0, 1.0], [1.0, 5.0], [-0.5, 1.0], [2.0, 1.0], [1.0, 0.0]])
    np.testing.assert_array_equal(grid.segments_intersect(p0, p1, a, b), [1, 0, 0, 0, 1])
    # Parallel (collinear) segments are reported as not crossing.
    assert not grid.segments_intersect(np.array([0.0, 1.0]), np.array([0.0, 2.0]), a, b)
    # Progress in a rectangle is the projection on the corridor axis; 0 and 1 on the sides.
    ws = np.array([[0.0, 0.0], [0.0, 20.0], [25.0, 20.0], [25.0, 0.0]])
    pts = np.array([[0.0, 3.0], [25.0, 7.0], [10.0, 19.0], [-2.0, 1.0], [30.0, 1.0]])
    p = grid.corridor_progress(pts, ws[0], ws[1], ws[2], ws[3])
    np.testing.assert_allclose(p, [0.0, 1.0, 0.4, 0.0, 1.0], atol=1e-12)
    # Same in a non-rectangular quadrilateral given in the other orientation.
    quad = np.array([[0.0, 0.0], [2.0, 20.0], [24.0, 18.0], [26.0, -1.0]])[[1, 0, 3, 2]]
    mid_in, mid_out = quad[:2].mean(0), quad[2:].mean(0)
    p = grid.corridor_progress(
        np.stack([mid_in, mid_out, mid_in - [1.0, 0.0], mid_out + [1.0, 0.0]]),
        quad[0],
        quad[1],
        quad[2],
        quad[3],
    )
    np.testing.assert_allclose(p, [0.0, 1.0, 0.0, 1.0], atol=1e-9)
    line = mid_in + np.linspace(0, 1, 50)[:, None] * (mid_out - mid_in)
    p = grid.corridor_progress(line, quad[0], quad[1], quad[2], quad[3])
    assert np.all(np.diff(p) > 0)


def test_wrap_angle_range_and_identity():
    a = np.linspace(-20, 20, 2001)
    w = grid.wrap_angle(a)
    assert np.all((w >= -np.pi) & (w < np.pi))
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)
    assert grid.wrap_angle(np.pi) == pytest.approx(-np.pi)


# ---- occupancy grid --------------------------------------------------------------------
def test_occupancy_grid_matches_swept_path_brute_force():
    rng = np.random.default_rng(5)
    dirs = np.radians([-45.0, -30.0, -15.0, 0.0, 15.0, 30.0, 45.0])
    dists = np.arange(1.0, 11.0)
    s = np.arange(0.0, 10.0 + H / 2, H)
    ones = 0
    for _ in range(10):
        pos = rng.uniform(0, 10, size=2)
        heading = rng.uniform(-np.pi, np.pi)
        centres = pos + rng.uniform(-10, 10, size=(8, 2))
        radii = rng.uniform(0.8, 2.5, size=8)
        occ = grid.occupancy_grid(pos, np.asarray(heading), centres, radii, dirs, dists)
        assert occ.shape == (10, 7)
        u = np.stack([np.cos(heading + dirs), np.sin(heading + dirs)], -1)  # (K, 2)
        pts = pos + s[None, :, None] * u[:, None]  # (K, S, 2)
        clear = (np.linalg.norm(pts[:, :, None] - centres, axis=-1) - radii).min(-1)  # (K, S)
        for j, d in enumerate(dists):
            sweep = clear[:, s <= d].min(axis=1)  # (K,)
            certain = np.abs(sweep) > 5e-3
            np.testing.assert_array_equal(occ[j][certain], (sweep <= 0)[certain])
        ones += occ.sum()
        # Along each direction the cells are monotone in distance (a swept path only grows).
        assert np.all(np.diff(occ, axis=0) >= 0)
    assert 0 < ones < 10 * 10 * 7


def test_occupancy_grid_velocity_dimension_and_batching():
    rng = np.random.default_rng(6)
    dirs = np.radians([-30.0, 0.0, 30.0])
    dists = np.outer([0.5, 1.0], np.arange(1.0, 6.0))  # (S=2, J=5)
    pos = rng.uniform(0, 5, size=(4, 2))
    heading = rng.uniform(-np.pi, np.pi, size=4)
    centres = rng.uniform(0, 8, size=(4, 6, 2))
    radii = rng.uniform(0.5, 1.5, size=(4, 6))
    occ = grid.occupancy_grid(pos, heading, centres, radii, dirs, dists)
    assert occ.shape == (4, 2, 5, 3)
    assert np.all(occ[:, 0] <= occ[:, 1])  # the slower row looks less far
    for i in range(4):  # batched equals one by one
        np.testing.assert_array_equal(
            occ[i], grid.occupancy_grid(pos[i], heading[i], centres[i], radii[i], dirs, dists)
        )


# ---- validation ------------------------------------------------------------------------
@pytest.mark.parametrize(
    "quad, match",
    [
        ([[0, 0], [0, 1], [1, 1]], "4 corners"),
        ([[0, 0, 0], [0, 1, 0], [1, 1, 0], [1, 0, 0]], "4 corners"),
        ([[0, 0], [0, 1], [np.nan, 1], [1, 0]], "finite"),
        ([[0, 0], [0, 1], [np.inf, 1], [1, 0]], "finite"),
        ([[0, 0], [0, 1], [0, 2], [0, 3]], "degenerate"),
        ([[0, 0], [0, 0], [0, 0], [0, 0]], "degenerate"),
        ([[0, 0], [0, 10], [10, 10], [3, 7]], "convex"),  # dart (reflex corner)
        ([[0, 0], [10, 10], [0, 10], [10, 0]], "degenerate|convex"),  # symmetric bow-tie
        ([[0, 0], [10, 10], [0, 14], [12, 0]], "convex"),  # bow-tie: self-intersecting
        ([[0, 0], [0, 5], [0, 10], [10, 10]], "convex"),  # three collinear corners
    ],
)
def test_validate_convex_quadrilateral_rejects(quad, match):
    with pytest.raises(ValueError, match=match):
        grid.validate_convex_quadrilateral(np.asarray(quad, dtype=float))


def test_validate_convex_quadrilateral_accepts_both_orientations():
    q = np.array([[0.0, 0.0], [1.0, 8.0], [12.0, 9.0], [10.0, -1.0]])
    for v in (q, q[::-1]):
        out = grid.validate_convex_quadrilateral(v.tolist())
        assert out.shape == (4, 2) and out.dtype == np.float64
        np.testing.assert_array_equal(out, v)


# ---- NumPy / JAX parity -----------------------------------------------------------------
def test_ray_convex_exit_distance_equals_polygon_distance_inside_and_zero_outside():
    rng = np.random.default_rng(11)
    n_inside = 0
    for _ in range(20):
        quad = _random_convex_quad(rng)
        origin = rng.uniform(-8, 8, size=(16, 2))
        dirs = _rays(rng, 16, 12)
        got = grid.ray_convex_exit_distance(origin, dirs, quad)
        inside = grid.point_in_convex_polygon(origin, quad)
        n_inside += inside.sum()
        want = grid.ray_polygon_distance(origin, dirs, quad)
        np.testing.assert_allclose(got[inside], want[inside], rtol=1e-5, atol=1e-5)  # float32
        assert np.all(got[~inside] == 0.0)
    assert 0 < n_inside < 320
    # Parallel to two sides from inside a rectangle (both orientations of the corners).
    rect = np.array([[0.0, 0.0], [0.0, 20.0], [25.0, 20.0], [25.0, 0.0]])
    u = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    for q in (rect, rect[::-1]):
        np.testing.assert_allclose(
            grid.ray_convex_exit_distance(np.array([5.0, 3.0]), u, q),
            [20.0, 17.0, 5.0, 3.0],
            rtol=1e-6,
        )


def test_rotated_unit_vectors_equal_unit_vectors_of_the_sum():
    rng = np.random.default_rng(12)
    heading = rng.uniform(-4, 4, size=(8,))
    off = np.radians([-45.0, -10.0, 0.0, 30.0, 170.0])
    np.testing.assert_allclose(
        grid.rotated_unit_vectors(heading, off),
        grid.unit_vectors(heading[:, None] + off),
        atol=1e-6,
    )


def test_numpy_jax_parity_of_every_kernel():
    rng = np.random.default_rng(7)
    f = lambda *s: rng.uniform(-10, 10, size=s).astype(np.float32)  # noqa: E731
    origin, centres = f(32, 2), f(32, 6, 2)
    radii = rng.uniform(0.5, 2.0, size=(32, 6)).astype(np.float32)
    dirs = _rays(rng, 32, 5).astype(np.float32)
    heading = f(32)
    quad = _random_convex_quad(rng).astype(np.float32)
    end = origin + f(32, 2) / 5
    k_dirs = np.radians([-45.0, 0.0, 45.0]).astype(np.float32)
    dists = np.arange(1.0, 8.0, dtype=np.float32)
    cases = [
        (grid.ray_circle_hit, (origin, dirs, centres, radii)),
        (grid.segment_circle_hit, (origin, end, centres, radii)),
        (grid.circle_clearance, (origin, centres, radii)),
        (grid.ray_polygon_distance, (origin, dirs, quad)),
        (lambda o, d: grid.ray_convex_exit_distance(o, d, quad), (origin, dirs)),
        (lambda h: grid.rotated_unit_vectors(h, k_dirs), (heading,)),
        (grid.point_in_convex_polygon, (origin, quad)),
        (grid.corridor_progress, (origin, quad[0], quad[1], quad[2], quad[3])),
        (grid.segments_intersect, (origin, end, quad[0], quad[2])),
        (grid.occupancy_grid, (origin, heading, centres, radii, k_dirs, dists)),
        (grid.unit_vectors, (heading,)),
        (grid.wrap_angle, (heading * 3,)),
    ]
    for fn, args in cases:
        out_np = fn(*args)
        out_jx = jax.jit(fn)(*(jnp.asarray(a) for a in args))  # jit: one compile, not per-op
        assert isinstance(out_np, np.ndarray | np.generic), fn.__name__
        assert isinstance(out_jx, jnp.ndarray), fn.__name__
        np.testing.assert_allclose(
            np.asarray(out_jx, np.float64),
            np.asarray(out_np, np.float64),
            rtol=1e-5,
            atol=1e-5,
            err_msg=fn.__name__,
        )


def test_numpy_callers_never_import_jax():
    code = (
        "import sys, numpy as np\n"
        "from jaxrov import grid\n"
        "grid.occupancy_grid(np.zeros(2), np.zeros(()), np.ones((3, 2)), np.ones(3),"
        " np.zeros(4), np.ones(5))\n"
        "grid.ray_polygon_distance(np.zeros(2), np.ones((3, 2)), np.eye(2).repeat(2, 0))\n"
        "assert 'jax' not in sys.modules, 'jax was imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_no_circles_means_no_hit_in_numpy_and_jax():
    origin, dirs = np.zeros(2, np.float32), np.eye(2, dtype=np.float32)
    centres, radii = np.zeros((0, 2), np.float32), np.zeros((0,), np.float32)
    for xp_args in (
        (origin, dirs, centres, radii),
        tuple(jnp.asarray(a) for a in (origin, dirs, centres, radii)),
    ):
        assert np.isinf(np.asarray(grid.ray_circle_hit(*xp_args))).all()
        assert np.isinf(np.asarray(grid.circle_clearance(xp_args[0], xp_args[2], xp_args[3])))
    occ = grid.occupancy_grid(
        origin, np.float32(0.0), centres, radii, np.zeros(3, np.float32), np.ones(4, np.float32)
    )
    assert occ.shape == (4, 3) and not occ.any()


# ---- point to segment / polyline, quad sampling, the ray inside test ---------------------
def _brute_polyline_distance(points, line, n=20001):
    s = np.linspace(0.0, 1.0, n)
    samples = np.concatenate(
        [a + s[:, None] * (b - a) for a, b in zip(line[:-1], line[1:], strict=True)]
    )
    return np.min(np.linalg.norm(points[:, None] - samples[None], axis=-1), axis=-1)


@pytest.mark.parametrize(
    "line",
    [
        np.array([[0.0, 0.0], [3.0, 4.0]]),
        np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 3.0], [5.0, 1.0]]),
    ],
)
def test_point_segment_distance_matches_dense_sampling_in_numpy_and_jax(line):
    rng = np.random.default_rng(0)
    pts = rng.uniform(-3.0, 7.0, (200, 2))
    want = _brute_polyline_distance(pts, line)
    got = grid.point_segment_distance(pts, line)
    assert isinstance(got, np.ndarray) and got.shape == (200,)
    np.testing.assert_allclose(got, want, atol=1e-3)  # the sampling step bounds the error
    got_j = grid.point_segment_distance(jnp.asarray(pts, jnp.float32), jnp.asarray(line))
    assert isinstance(got_j, jax.Array)
    np.testing.assert_allclose(np.asarray(got_j), got, atol=1e-5)
    # batched points (..., 2) and a point on the line
    assert grid.point_segment_distance(pts.reshape(10, 20, 2), line).shape == (10, 20)
    assert grid.point_segment_distance(line[0], line) == 0.0
    with pytest.raises(ValueError, match="polyline"):
        grid.point_segment_distance(pts, line[:1])


def test_quad_point_is_uniform_in_the_quad_and_the_same_in_numpy_and_jax():
    quad = np.array([[0.0, 0.0], [-2.0, 20.0], [26.0, 24.0], [23.0, -3.0]])
    rng = np.random.default_rng(1)
    w, u, v = rng.uniform(size=(3, 40_000))
    pts = grid.quad_point(quad, w, u, v)
    assert pts.shape == (40_000, 2) and grid.point_in_convex_polygon(pts, quad).all()
    # uniform: the share in each triangle is its share of the area
    area1 = abs(float(grid.signed_area(quad[[0, 1, 2]])))
    frac1 = area1 / abs(float(grid.signed_area(quad)))
    in1 = grid.point_in_convex_polygon(pts, quad[[0, 1, 2]])
    assert abs(in1.mean() - frac1) < 0.01
    pj = grid.quad_point(quad, *(jnp.asarray(x, jnp.float32) for x in (w[:100], u[:100], v[:100])))
    np.testing.assert_allclose(np.asarray(pj), pts[:100], atol=1e-4)


def test_boundary_rays_agree_with_the_outcome_check_on_a_slanted_side():
    """Issue 10: a point within float32 rounding of a slanted side was inside for the
    outcome check but outside for the rays (all 12 read 0 while the episode ran)."""
    from jaxrov import task

    c = task.CorridorConfig(workspace_ned=((0, 0), (-2, 20), (26, 24), (23, -3)))
    for xp in (np, jnp):
        p = xp.asarray(np.array([13.282356, -1.7324812], np.float32))
        assert bool(grid.point_in_convex_polygon(p, c.workspace))
        rays = np.asarray(task.boundary_rays(c, p, xp.float32(0.3)))
        assert (rays > 0).sum() >= 6, rays  # only rays towards the side it is on read 0
        # and a point clearly outside still reads all zeros
        out = xp.asarray(np.array([13.0, -3.0], np.float32))
        assert not bool(grid.point_in_convex_polygon(out, c.workspace))
        assert np.all(np.asarray(task.boundary_rays(c, out, xp.float32(0.3))) == 0)


def test_fast_numpy_matches_numpy_exactly():
    """grid.namespace hands NumPy callers ``fast_numpy``: same values, dtypes and shapes
    as the NumPy functions it replaces, including NaN, inf and empty reductions."""
    from jaxrov.grid import fast_numpy as fnp

    rng = np.random.default_rng(0)
    x = rng.normal(size=(3, 4, 5)).astype(np.float32)
    x[0, 0, 0], x[1, 2, 3], x[2, 1, 0] = np.nan, np.inf, -np.inf
    b = x > 0
    empty = np.zeros((3, 0), np.float32)

    def same(a, r):
        a, r = np.asarray(a), np.asarray(r)
        assert a.dtype == r.dtype and a.shape == r.shape
        np.testing.assert_array_equal(a, r)

    assert grid.kernel_namespace(x, 1.0, np.float32(2), None) is fnp
    assert grid.namespace(x, 1.0, np.float32(2), None) is np  # the public contract
    for axis in (None, 0, -1):
        same(fnp.min(x, axis=axis), np.min(x, axis=axis))
        same(fnp.max(x, axis=axis), np.max(x, axis=axis))
        same(fnp.sum(x, axis=axis), np.sum(x, axis=axis))
        same(fnp.all(b, axis=axis), np.all(b, axis=axis))
        same(fnp.any(b, axis=axis), np.any(b, axis=axis))
        same(fnp.sum(b, axis=axis), np.sum(b, axis=axis))
    same(fnp.min(empty, axis=-1, initial=np.inf), np.min(empty, axis=-1, initial=np.inf))
    same(fnp.clip(x, 0.0, 1.0), np.clip(x, 0.0, 1.0))
    same(fnp.roll(x, -1, axis=0), np.roll(x, -1, axis=0))
    same(fnp.roll(x, 2, axis=0), np.roll(x, 2, axis=0))
    same(fnp.roll(x, 1, axis=1), np.roll(x, 1, axis=1))
    same(fnp.reshape(x, (12, 5)), np.reshape(x, (12, 5)))
    for arrays in (
        [x, x + 1],
        [np.float32(1), np.float32(2)],
        [np.zeros(3, np.float32), np.ones(3)],
        [np.int32(1), np.float32(2)],
    ):
        same(fnp.stack(arrays, axis=-1), np.stack(arrays, axis=-1))
        same(fnp.stack(arrays, axis=0), np.stack(arrays, axis=0))
    with pytest.raises(ValueError):
        fnp.stack([np.zeros(2), np.zeros(3)], axis=-1)


def test_segment_circle_clearance_against_dense_sampling_and_hit_test():
    rng = np.random.default_rng(4)
    start = rng.uniform(-5, 5, size=(64, 2))
    end = start + rng.uniform(-3, 3, size=(64, 2))
    centres = rng.uniform(-6, 6, size=(64, 5, 2))
    radii = rng.uniform(0.2, 2.0, size=(64, 5))
    got = grid.segment_circle_clearance(start, end, centres, radii)
    t = np.linspace(0.0, 1.0, 4001)
    pts = start[:, None] + t[None, :, None] * (end - start)[:, None]  # (64, T, 2)
    d = np.linalg.norm(pts[:, :, None] - centres[:, None], axis=-1) - radii[:, None]
    want = d.min(axis=(1, 2))
    assert got.shape == (64,)
    # Sampling finds the minimum to within half a sample spacing along the segment.
    seg_len = np.linalg.norm(end - start, axis=-1)
    assert np.all(got <= want + 1e-9)
    assert np.all(want - got <= seg_len / 4000 + 1e-9)
    hit = grid.segment_circle_hit(start, end, centres, radii)
    away = np.abs(got) > 1e-6
    np.testing.assert_array_equal(hit[away], (got <= 0)[away])
    assert 0 < hit.sum() < 64
    # A zero-length segment is a point; no circles -> inf; JAX parity.
    np.testing.assert_allclose(
        grid.segment_circle_clearance(start, start, centres, radii),
        grid.circle_clearance(start, centres, radii),
        atol=1e-12,
    )
    assert grid.segment_circle_clearance(start[0], end[0], np.zeros((0, 2)), np.zeros(0)) == np.inf
    f32 = [x.astype(np.float32) for x in (start, end, centres, radii)]
    np.testing.assert_allclose(
        np.asarray(grid.segment_circle_clearance(*map(jnp.asarray, f32))),
        grid.segment_circle_clearance(*f32),
        atol=1e-5,
    )


def test_inward_normal_points_into_the_polygon_for_either_orientation():
    quad = np.array([[0.0, 0.0], [-2.0, 20.0], [26.0, 24.0], [23.0, -3.0]])
    for q in (quad, quad[::-1]):
        n = grid.inward_normal(q[0], q[1], q)
        assert abs(np.linalg.norm(n) - 1.0) < 1e-12 and abs(np.dot(n, q[1] - q[0])) < 1e-9
        mid = 0.5 * (q[0] + q[1])
        assert grid.point_in_convex_polygon(mid + 0.1 * n, q)
        assert not grid.point_in_convex_polygon(mid - 0.1 * n, q)


def test_fast_numpy_scalar_paths_match_numpy_exactly():
    """fast_numpy's where/maximum/minimum pick between NumPy or Python scalars without a
    ufunc call: the same value, bits (signed zeros, NaN) and type as NumPy's own result
    (np.where's 0-d result as the scalar NumPy's ufuncs would return)."""
    import itertools

    from jaxrov.grid import fast_numpy as fnp

    scalars = [
        np.float32(1.5),
        np.float32(-0.0),
        np.float32(0.0),
        np.float32(np.nan),
        np.float32(np.inf),
        np.float64(2.5),
        np.float64(-0.0),
        np.int32(3),
        np.int64(-4),
        1.5,
        0.0,
        -0.0,
        float("nan"),
        2,
        0,
        True,
        np.bool_(False),
    ]

    def same(got, want):
        assert type(got) is type(want), (got, want)
        assert np.asarray(got).tobytes() == np.asarray(want).tobytes(), (got, want)

    scalars += [np.asarray(np.float32(-0.0)), np.asarray(np.float64(3.0)), np.asarray(np.int64(2))]
    for x, y in itertools.product(scalars, scalars):
        same(fnp.maximum(x, y), np.maximum(x, y))
        same(fnp.minimum(x, y), np.minimum(x, y))
        for cond in (True, False, np.bool_(True), np.bool_(False)):
            same(fnp.where(cond, x, y), np.where(cond, x, y)[()])
    a = np.array([1.0, -2.0, np.nan], np.float32)
    same(fnp.where(a > 0, a, np.float32(0)), np.where(a > 0, a, np.float32(0)))
    same(fnp.maximum(a, 0.0), np.maximum(a, 0.0))
    x = np.random.default_rng(1).normal(size=(3, 5)).astype(np.float32)
    for axis in (None, -1, 0):
        want = np.min(x, axis=axis, initial=np.inf, where=x > 0)
        same(fnp.min(x, axis=axis, initial=np.inf, where=x > 0), want)
    with pytest.raises(ValueError):
        fnp.min(x, where=x > 0)  # NumPy's own rule: a masked minimum needs an initial
    v, empty = x[0], np.zeros(0, np.float32)
    for axis in (None, 0, -1):  # 1-D reductions (their own fast path)
        same(fnp.min(v, axis=axis, initial=np.inf), np.min(v, axis=axis, initial=np.inf))
        same(fnp.min(empty, axis=axis, initial=np.inf), np.min(empty, axis=axis, initial=np.inf))
        want = np.min(v, axis=axis, initial=np.inf, where=v > 0)
        same(fnp.min(v, axis=axis, initial=np.inf, where=v > 0), want)
        same(fnp.all(v > -1, axis=axis), np.all(v > -1, axis=axis))
        same(fnp.any(v > 5, axis=axis), np.any(v > 5, axis=axis))
        same(fnp.any(empty > 0, axis=axis), np.any(empty > 0, axis=axis))
    same(fnp.clip(np.float32(3.0), 0.0, 1.0), np.clip(np.float32(3.0), 0.0, 1.0))
    same(fnp.clip(a, 0.0, 1.0), np.clip(a, 0.0, 1.0))
    same(
        fnp.stack([np.float32(1), np.float32(2)], axis=-1),
        np.stack([np.float32(1), np.float32(2)], -1),
    )


def test_dtype_constants_are_what_numpy_converts_a_python_float_to():
    for like in (np.zeros(3, np.float32), np.float64(1.0), jnp.zeros(2, jnp.float32)):
        c = grid.const_like(1e-9, like)
        assert c.shape == () and c.dtype == like.dtype and not c.flags.writeable
        assert (np.asarray(like) * 0 + c).dtype == (np.asarray(like) * 0 + 1e-9).dtype
        assert c == np.asarray(like, like.dtype).dtype.type(1e-9)
    assert (
        grid.const_like(0.5, np.zeros(2, np.int32)) == 0.5
        and type(grid.const_like(0.5, 3)) is float
    )


def test_cached_constants_by_identity_only_for_immutable_inputs():
    """Read-only arrays and tuples are looked up by identity; a writeable array by its
    bytes, so changing it in place gives a fresh result, never a stale one."""
    calls = []

    def fn(a):
        calls.append(1)
        return np.asarray(a, np.float64) * 2

    frozen = np.array([1.0, 2.0])
    frozen.setflags(write=False)
    first = grid._cached_constant("test_identity", fn, frozen)
    assert grid._cached_constant("test_identity", fn, frozen) is first and len(calls) == 1
    assert ("test_identity", id(frozen)) in grid._CONSTANTS_BY_ID
    mutable = np.array([5.0, 6.0])
    np.testing.assert_array_equal(grid._cached_constant("test_identity", fn, mutable), [10, 12])
    mutable[0] = 7.0
    np.testing.assert_array_equal(grid._cached_constant("test_identity", fn, mutable), [14, 12])
    assert ("test_identity", id(mutable)) not in grid._CONSTANTS_BY_ID
    view = frozen[:1]  # a view (made afresh by each caller): looked up by its bytes
    assert not grid._immutable(view) and grid._immutable(((0.0, 1.0), (2.0, 3.0)))
    assert not grid._immutable((np.zeros(2),))
    with pytest.raises(ValueError):
        first[0] = 0.0  # results are read-only


def test_one_vehicle_kernels_equal_the_batched_ones_bit_for_bit():
    """The single-vehicle NumPy path (NumPy scalars, 0-d operands, one-ray swept test) gives
    exactly the batched path's values, row by row, and matches jax.numpy's batch."""
    rng = np.random.default_rng(11)
    b = 48
    pos = rng.uniform(-2, 12, size=(b, 2)).astype(np.float32)
    new = (pos + rng.uniform(-1.5, 1.5, size=(b, 2))).astype(np.float32)
    head = rng.uniform(-4, 4, size=b).astype(np.float32)
    centres = rng.uniform(0, 10, size=(b, 6, 2)).astype(np.float32)
    radii = rng.uniform(0.3, 2.0, size=(b, 6)).astype(np.float32)
    quad = np.array([[0, 0], [-1, 11], [10, 12], [9, -1]], np.float32)
    quad.setflags(write=False)
    offsets = (0.0, 0.4, -0.9, 2.0)
    dist = np.arange(1, 6, dtype=np.float32)
    fns = {
        "occupancy": lambda p, q, h, c, r: grid.occupancy_grid(p, h, c, r, offsets, dist),
        "segment": lambda p, q, h, c, r: grid.segment_circle_hit(p, q, c, r),
        "exit": lambda p, q, h, c, r: grid.ray_convex_exit_distance(
            p, grid.rotated_unit_vectors(h, offsets), quad
        ),
        "inside": lambda p, q, h, c, r: grid.point_in_convex_polygon(q, quad),
        "gate": lambda p, q, h, c, r: grid.segments_intersect(p, q, quad[2], quad[3]),
        "progress": lambda p, q, h, c, r: grid.corridor_progress(q, *quad),
    }
    for name, f in fns.items():
        batched = np.asarray(f(pos, new, head, centres, radii))
        on_jax = np.asarray(f(*(jnp.asarray(x) for x in (pos, new, head, centres, radii))))
        np.testing.assert_allclose(on_jax, batched, rtol=1e-5, atol=1e-5, err_msg=name)
        for i in range(b):
            one = f(pos[i], new[i], head[i], centres[i], radii[i])
            assert np.asarray(one).dtype == batched.dtype, name
            assert np.asarray(one).tobytes() == batched[i].tobytes(), (name, i)
