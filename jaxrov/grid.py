"""Planar geometry kernels, written once for NumPy and JAX.

Everything here is a pure array function: points, rays, circles and convex polygons in
local NED metres (x north, y east). No rewards, no episodes. The same source runs on
``numpy`` arrays (the deployment loop on the companion computer, which must not import
JAX) and on ``jax.numpy`` arrays (the batched environment, the DWA planner), because each
kernel picks its array namespace from its inputs (:func:`namespace`) and uses only
operations that both namespaces share. Parity between the two is a test
(``tests/test_grid.py``), not a hope.

All kernels broadcast over leading dimensions, so one call handles one vehicle or a
batch; under ``jax.vmap`` they see single-vehicle shapes.

Heading convention (the one used everywhere in jaxrov, see :mod:`jaxrov.frames`):
``heading_rad`` is measured from north, positive towards east (clockwise seen from
above), so a unit step along heading psi moves ``(cos psi, sin psi)`` in (north, east).
"""

from __future__ import annotations

import numpy as np

#: Returned by the ray kernels when a ray hits nothing (before any clipping).
NO_HIT = np.inf


def namespace(*arrays):
    """The array module (``numpy`` or ``jax.numpy``) that the inputs belong to.

    JAX is imported only when a JAX array or tracer is among the inputs, so NumPy callers
    never pay for (or depend on) JAX.
    """
    for a in arrays:
        if type(a).__module__.split(".", 1)[0] in ("jax", "jaxlib"):
            import jax.numpy as jnp

            return jnp
    return np


def unit_vectors(angle_rad):
    """Unit vectors ``(..., 2)`` (north, east) of headings ``angle_rad`` ``(...)``."""
    xp = namespace(angle_rad)
    return xp.stack([xp.cos(angle_rad), xp.sin(angle_rad)], axis=-1)


def rotated_unit_vectors(heading_rad, offsets_rad):
    """Unit vectors ``(..., K, 2)`` of ``heading_rad[..., None] + offsets_rad``.

    ``offsets_rad`` ``(K,)`` are usually constants (grid directions, ray angles): their
    cosines and sines are then computed once in NumPy and rotated by the heading, so a
    batch pays one ``cos``/``sin`` per vehicle instead of one per ray.
    """
    xp = namespace(heading_rad, offsets_rad)
    if namespace(offsets_rad) is np:
        off = np.asarray(offsets_rad, dtype=np.float64)
        ca, sa = np.cos(off).astype(np.float32), np.sin(off).astype(np.float32)
    else:  # traced offsets: same maths, computed in the graph
        ca, sa = xp.cos(offsets_rad), xp.sin(offsets_rad)
    ch = xp.cos(heading_rad)[..., None]
    sh = xp.sin(heading_rad)[..., None]
    return xp.stack([ch * ca - sh * sa, sh * ca + ch * sa], axis=-1)


def wrap_angle(angle_rad):
    """Wrap angles to ``[-pi, pi)``."""
    return (angle_rad + np.pi) % (2.0 * np.pi) - np.pi


def ray_circle_hit(origin, direction, centres, radii):
    """Distance along each ray to the first circle it meets.

    Args:
      origin: ``(..., 2)`` ray origins, NED metres.
      direction: ``(..., R, 2)`` unit direction vectors (R rays per origin).
      centres: ``(..., N, 2)`` circle centres, NED metres.
      radii: ``(..., N)`` circle radii, metres (already inflated by any safety radius).

    Returns:
      ``(..., R)`` distance in metres to the first intersection with any circle; ``0`` when
      the origin lies inside (or on) a circle; ``inf`` when the ray misses every circle.
      A tangent ray counts as a hit.
    """
    xp = namespace(origin, direction, centres, radii)
    # Components split by hand: elementwise code that XLA fuses, no tiny contractions.
    wx = origin[..., 0, None] - centres[..., 0]  # (..., N): from centre to origin
    wy = origin[..., 1, None] - centres[..., 1]
    ux = direction[..., 0][..., :, None]  # (..., R, 1)
    uy = direction[..., 1][..., :, None]
    b = ux * wx[..., None, :] + uy * wy[..., None, :]  # (..., R, N): w . u
    c = (wx * wx + wy * wy - radii * radii)[..., None, :]  # (..., 1, N): |w|^2 - r^2
    disc = b * b - c
    # Nearest root of t^2 + 2 b t + c = 0; clamp keeps the untaken branch finite.
    t_near = -b - xp.sqrt(xp.maximum(disc, 0.0))
    hit = (disc >= 0.0) & (t_near >= 0.0)
    t = xp.where(c <= 0.0, 0.0, xp.where(hit, t_near, NO_HIT))
    return xp.min(t, axis=-1, initial=NO_HIT)  # initial: no circles (N = 0) -> no hit


def segment_circle_hit(start, end, centres, radii):
    """Whether the straight segment ``start -> end`` touches any circle.

    This is the swept-path test (no tunnelling through thin obstacles between two
    positions). Shapes: ``start``, ``end`` ``(..., 2)``; ``centres`` ``(..., N, 2)``;
    ``radii`` ``(..., N)``. Returns ``(...)`` bool.
    """
    xp = namespace(start, end, centres, radii)
    delta = end - start
    length = xp.sqrt(xp.sum(delta * delta, axis=-1))
    safe = xp.maximum(length, 1e-12)
    direction = (delta / safe[..., None])[..., None, :]
    t = ray_circle_hit(start, direction, centres, radii)[..., 0]
    return t <= length


def circle_clearance(points, centres, radii):
    """Signed clearance ``min_i(|p - c_i| - r_i)`` in metres; negative inside a circle.

    ``points`` ``(..., 2)``; ``centres`` ``(..., N, 2)``; ``radii`` ``(..., N)``.
    Returns ``(...)``.
    """
    xp = namespace(points, centres, radii)
    d = points[..., None, :] - centres
    return xp.min(xp.sqrt(xp.sum(d * d, axis=-1)) - radii, axis=-1, initial=NO_HIT)


def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def ray_polygon_distance(origin, direction, vertices):
    """Distance along each ray to the first crossing of a polygon's boundary.

    Args:
      origin: ``(..., 2)`` ray origins, NED metres.
      direction: ``(..., R, 2)`` unit direction vectors.
      vertices: ``(V, 2)`` polygon corners in order (either orientation).

    Returns:
      ``(..., R)`` distance in metres to the nearest edge crossing at ``t >= 0``; ``inf``
      when no edge is crossed (only possible from outside). Rays parallel to an edge do
      not cross it.
    """
    xp = namespace(origin, direction, vertices)
    a = vertices
    e = xp.roll(vertices, -1, axis=0) - vertices  # (V, 2) edge vectors
    # Solve origin + t u = a + s e for each ray and edge.
    u = direction[..., :, None, :]  # (..., R, 1, 2)
    ao = a - origin[..., None, None, :]  # (..., 1, V, 2)
    denom = _cross(u, e)  # (..., R, V)
    parallel = xp.abs(denom) < 1e-12
    safe = xp.where(parallel, 1.0, denom)
    t = _cross(ao, e) / safe
    s = _cross(ao, u) / safe
    valid = (~parallel) & (t >= 0.0) & (s >= 0.0) & (s <= 1.0)
    return xp.min(xp.where(valid, t, NO_HIT), axis=-1)


def ray_convex_exit_distance(origin, direction, vertices):
    """Distance along each ray from a point inside a convex polygon to its boundary.

    The polygon is the intersection of its sides' half-planes, so the ray leaves it at
    ``min_i d_i / (n_i . u)`` over the sides it moves towards (``n_i`` outward unit normal,
    ``d_i`` the point's distance to side ``i``). Equal to :func:`ray_polygon_distance` from
    inside, and much cheaper (no edge parameter, no crossing test). From outside the
    polygon (as :func:`point_in_convex_polygon` decides, the outcome check's test) it
    returns 0: the point has already left it.

    ``origin`` ``(..., 2)``; ``direction`` ``(..., R, 2)`` unit vectors; ``vertices``
    ``(V, 2)`` a convex polygon (NumPy constant, either orientation). Returns ``(..., R)``.
    """
    xp = namespace(origin, direction)
    v = np.asarray(vertices, dtype=np.float64)
    e = np.roll(v, -1, axis=0) - v
    sign = np.sign(float(signed_area(v)))
    n = sign * np.stack([e[:, 1], -e[:, 0]], axis=-1) / np.linalg.norm(e, axis=-1, keepdims=True)
    off = np.sum(n * v, axis=-1)  # n_i . a_i
    n = n.astype(np.float32)
    # d_i = n_i . a_i - n_i . p  (>= 0 inside), shape (..., V)
    d = off.astype(np.float32) - (origin[..., 0, None] * n[:, 0] + origin[..., 1, None] * n[:, 1])
    toward = direction[..., 0][..., :, None] * n[:, 0] + direction[..., 1][..., :, None] * n[:, 1]
    # Inside as the outcome check decides it (point_in_convex_polygon, with its tolerance):
    # a point on a side within rounding must not read as outside here while the episode
    # goes on. There d_i may be a hair below 0: the ray towards that side reads 0.
    d = xp.maximum(d, 0.0)
    t = xp.where(toward > 1e-12, d[..., None, :] / xp.where(toward > 1e-12, toward, 1.0), NO_HIT)
    inside = point_in_convex_polygon(origin, vertices)
    return xp.where(inside[..., None], xp.min(t, axis=-1), 0.0)


def signed_area(vertices):
    """Shoelace signed area of a polygon ``(V, 2)``: positive when the corners run
    counter-clockwise in the (north, east) plane."""
    xp = namespace(vertices)
    return 0.5 * xp.sum(_cross(vertices, xp.roll(vertices, -1, axis=0)))


def point_in_convex_polygon(points, vertices):
    """Whether points ``(..., 2)`` lie inside (or on) a convex polygon ``(V, 2)``.

    Works for either corner orientation. Returns ``(...)`` bool.
    """
    xp = namespace(points, vertices)
    e = xp.roll(vertices, -1, axis=0) - vertices
    rel = points[..., None, :] - vertices  # (..., V, 2)
    side = _cross(e, rel) * xp.sign(signed_area(vertices))  # >= 0 inside
    return xp.all(side >= -1e-9, axis=-1)


def line_distance(points, a, b):
    """Signed distance from points ``(..., 2)`` to the infinite line through ``a`` and
    ``b`` (``(2,)`` each), positive on the left of ``a -> b`` in the (north, east) plane."""
    xp = namespace(points, a, b)
    e = b - a
    return _cross(e, points - a) / xp.sqrt(xp.sum(e * e))


def corridor_progress(points, entry_a, entry_b, exit_a, exit_b):
    """Normalised progress ``p in [0, 1]`` from the entry side to the exit side.

    ``p = d_entry / (d_entry + d_exit)`` with ``d`` the distances to the two side lines,
    signed positive towards the corridor; in a rectangle this is the plain projection on
    the corridor axis, and for any convex quadrilateral it is 0 on the entry side and 1 on
    the exit side. Behind the entry line it is 0 and beyond the exit line 1 (the signs make
    it clip there instead of folding back).
    """
    xp = namespace(points, entry_a, exit_a)
    inward_in = xp.sign(line_distance(0.5 * (exit_a + exit_b), entry_a, entry_b))
    inward_out = xp.sign(line_distance(0.5 * (entry_a + entry_b), exit_a, exit_b))
    d_in = inward_in * line_distance(points, entry_a, entry_b)
    d_out = inward_out * line_distance(points, exit_a, exit_b)
    return xp.clip(d_in / xp.maximum(d_in + d_out, 1e-12), 0.0, 1.0)


def segments_intersect(p0, p1, a, b):
    """Whether segments ``p0 -> p1`` (``(..., 2)``) and ``a -> b`` (``(2,)``) intersect."""
    xp = namespace(p0, p1, a, b)
    d = p1 - p0
    e = b - a
    denom = _cross(d, e)
    parallel = xp.abs(denom) < 1e-12
    safe = xp.where(parallel, 1.0, denom)
    ap = a - p0
    t = _cross(ap, e) / safe
    s = _cross(ap, d) / safe
    return (~parallel) & (t >= 0.0) & (t <= 1.0) & (s >= 0.0) & (s <= 1.0)


def occupancy_grid(position, heading_rad, centres, radii, directions_rad, distances_m):
    """The virtual occupancy grid ``O_jk`` (paper, "Obstacle Detection via Occupancy Grid").

    Cell ``(j, k)`` is 1 when travelling straight from ``position`` along
    ``heading_rad + directions_rad[k]`` for ``distances_m[j]`` would touch a circle: the
    swept path, from the analytic first hit of the ray (not a point sample).

    Args:
      position: ``(..., 2)`` NED metres.
      heading_rad: ``(...)`` heading from north, clockwise.
      centres, radii: ``(..., N, 2)``, ``(..., N)`` obstacles already inflated by the
        vehicle's safety radius.
      directions_rad: ``(K,)`` directions relative to the heading (constants).
      distances_m: ``(J,)`` detection distances, or ``(S, J)`` for the optional velocity
        dimension (one row of distances per speed); shared by every vehicle in a batch.

    Returns:
      ``(..., J, K)`` (or ``(..., S, J, K)``) in {0, 1}, the dtype of ``position``.
    """
    xp = namespace(position, heading_rad, centres, directions_rad, distances_m)
    t = ray_circle_hit(position, rotated_unit_vectors(heading_rad, directions_rad), centres, radii)
    t = xp.reshape(t, t.shape[:-1] + (1,) * distances_m.ndim + t.shape[-1:])
    return (t <= distances_m[..., None]).astype(position.dtype)


def validate_convex_quadrilateral(vertices, *, min_area_m2: float = 1e-3) -> np.ndarray:
    """Check a workspace quadrilateral and return it as a ``(4, 2)`` float array.

    Raises ``ValueError`` (with the offending corners) for a wrong shape, non-finite
    values, a degenerate (near-zero area or collinear) or non-convex or self-intersecting
    quadrilateral. NumPy only: this runs at configuration time.
    """
    v = np.asarray(vertices, dtype=np.float64)
    if v.shape != (4, 2):
        raise ValueError(
            f"workspace must be 4 corners (north, east) in metres, got shape {v.shape}"
        )
    if not np.all(np.isfinite(v)):
        raise ValueError(f"workspace corners must be finite, got {v.tolist()}")
    area = float(signed_area(v))
    if abs(area) < min_area_m2:
        raise ValueError(
            f"workspace quadrilateral is degenerate (area {area:.3g} m^2): {v.tolist()}"
        )
    e = np.roll(v, -1, axis=0) - v
    turns = _cross(e, np.roll(e, -1, axis=0))
    scale = np.linalg.norm(e, axis=1) * np.linalg.norm(np.roll(e, -1, axis=0), axis=1)
    if np.any(np.abs(turns) <= 1e-9 * scale) or not (np.all(turns > 0) or np.all(turns < 0)):
        raise ValueError(
            "workspace quadrilateral must be strictly convex with corners in order "
            f"(no three collinear, no crossing sides), got {v.tolist()}"
        )
    return v


def point_segment_distance(points, polyline):
    """Distance from points ``(..., 2)`` to a segment ``(2, 2)`` or a polyline ``(K, 2)``
    (``K >= 2`` corners, the distance to the nearest of its ``K - 1`` segments). Returns
    ``(...)``. NumPy or jax.numpy, picked from the inputs."""
    xp = namespace(points, polyline)
    line = xp.asarray(polyline)
    if line.ndim != 2 or line.shape[-1] != 2 or line.shape[0] < 2:
        raise ValueError(f"polyline must be (K >= 2, 2) corners, got shape {line.shape}")
    best = None
    for k in range(line.shape[0] - 1):  # static: a gate is one segment, a track a few
        a, seg = line[k], line[k + 1] - line[k]
        rel = points - a
        s = xp.clip(xp.sum(rel * seg, axis=-1) / xp.maximum(xp.sum(seg * seg), 1e-30), 0.0, 1.0)
        off = rel - s[..., None] * seg
        d = xp.sqrt(xp.sum(off * off, axis=-1))
        best = d if best is None else xp.minimum(best, d)
    return best


def quad_point(quad, w, u, v):
    """Map uniform draws to points uniform in a convex quadrilateral ``quad`` ``(4, 2)``
    (a NumPy constant): ``w`` picks one of its triangles (0, 1, 2) / (0, 2, 3) by area,
    ``u, v`` a uniform point in it (reflected into the triangle when ``u + v > 1``).
    ``w, u, v`` ``(...)`` in [0, 1) from the caller's own random stream. Returns
    ``(..., 2)``, in the draws' namespace (with jax.numpy, the corners as float32)."""
    xp = namespace(w, u, v)
    q = np.asarray(quad, dtype=np.float64)
    area1 = abs(float(signed_area(q[[0, 1, 2]])))
    area2 = abs(float(signed_area(q[[0, 2, 3]])))
    first = w < area1 / (area1 + area2)
    flip = u + v > 1.0
    u, v = xp.where(flip, 1.0 - u, u), xp.where(flip, 1.0 - v, v)
    a, b, c, d = (xp.asarray(x) for x in q)
    p = xp.where(first[..., None], b - a, c - a)
    r = xp.where(first[..., None], c - a, d - a)
    return a + u[..., None] * p + v[..., None] * r
