"""Planar geometry kernels, written once for NumPy and JAX.

Everything here is a pure array function: points, rays, circles and convex polygons in
local NED metres (x north, y east). No rewards, no episodes. The same source runs on
``numpy`` arrays (the deployment loop on the companion computer, which must not import
JAX) and on ``jax.numpy`` arrays (the batched environment, the DWA planner), because each
kernel picks its array namespace from its inputs (:func:`kernel_namespace`) and uses only
operations that both namespaces share. The one primitive with a body per backend is
:func:`_dot2` (dot products of 2-vectors: a NumPy ``matmul``, elementwise products for XLA to
fuse), for speed, not for different maths. Parity between the two is a test
(``tests/test_grid.py``), not a hope.

All kernels broadcast over leading dimensions, so one call handles one vehicle or a
batch; under ``jax.vmap`` they see single-vehicle shapes.

Heading convention (the one used everywhere in jaxrov, see :mod:`jaxrov.frames`):
``heading_rad`` is measured from north, positive towards east (clockwise seen from
above), so a unit step along heading psi moves ``(cos psi, sin psi)`` in (north, east).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

#: Returned by the ray kernels when a ray hits nothing (before any clipping).
NO_HIT = np.inf

_CONSTANTS_0D: dict = {}
_CONSTANTS_F32: dict = {}  # the float32 ones again, by value (one lookup, no tuple)
_FLOAT32 = np.dtype(np.float32)


def const_like(value, like):
    """The Python float ``value`` as a read-only 0-d array of ``like``'s float dtype: the
    operand NumPy (and JAX) would convert it to in an operation with ``like``, made once.
    A NumPy ufunc on a small array takes about twice as long with a Python float operand as
    with a 0-d array. Anything else (no float dtype) gets ``value`` back unchanged."""
    dt = getattr(like, "dtype", None)
    if dt is _FLOAT32:  # the common case, keyed by the value alone
        out = _CONSTANTS_F32.get(value)
        if out is not None:
            return out
    out = _CONSTANTS_0D.get((value, dt))
    if out is None:
        if dt is None or np.dtype(dt).kind != "f":
            return value
        out = np.asarray(value, dtype=dt)
        out.setflags(write=False)
        _CONSTANTS_0D[(value, dt)] = out
        if dt is _FLOAT32:
            _CONSTANTS_F32[value] = out
    return out


def _one_axis(a, axis, keepdims):
    # A 1-D array reduced whole: the ufunc reduction without its axis argument (cheaper).
    return type(a) is np.ndarray and a.ndim == 1 and not keepdims and axis in (-1, 0, None)


def _fast_min(a, axis=None, initial=None, keepdims=False, where=None):
    if _one_axis(a, axis, keepdims):
        if initial is None:
            if where is None:
                return np.minimum.reduce(a)
        elif where is None:
            return np.minimum.reduce(a, initial=initial)
        else:
            return np.minimum.reduce(a, initial=initial, where=where)
    if where is not None:
        if initial is None:  # NumPy's own error (a minimum needs an initial with where)
            return np.min(a, axis=axis, keepdims=keepdims, where=where)
        return np.minimum.reduce(a, axis=axis, initial=initial, keepdims=keepdims, where=where)
    if initial is None:
        return np.minimum.reduce(a, axis=axis, keepdims=keepdims)
    return np.minimum.reduce(a, axis=axis, initial=initial, keepdims=keepdims)


def _fast_max(a, axis=None, initial=None, keepdims=False):
    if initial is None:
        return np.maximum.reduce(a, axis=axis, keepdims=keepdims)
    return np.maximum.reduce(a, axis=axis, initial=initial, keepdims=keepdims)


def _fast_sum(a, axis=None, dtype=None, keepdims=False):
    if dtype is None and _one_axis(a, axis, keepdims):
        return np.add.reduce(a)
    return np.add.reduce(a, axis=axis, dtype=dtype, keepdims=keepdims)


def _fast_all(a, axis=None, keepdims=False):
    # A 1-D array: count its non-zero elements (a plain C loop, several times cheaper than a
    # ufunc reduction on a few elements; NaN counts as true, as in the reduction).
    if _one_axis(a, axis, keepdims):
        return np.True_ if np.count_nonzero(a) == a.size else np.False_
    return np.logical_and.reduce(a, axis=axis, keepdims=keepdims)


def _fast_any(a, axis=None, keepdims=False):
    if _one_axis(a, axis, keepdims):
        return np.True_ if np.count_nonzero(a) else np.False_
    return np.logical_or.reduce(a, axis=axis, keepdims=keepdims)


def _fast_clip(a, a_min, a_max):
    if a_min is None or a_max is None:
        return np.clip(a, a_min, a_max)
    return _fast_minimum(_fast_maximum(a, a_min), a_max)


# NumPy scalar types and the Python operand types that take their dtype in an operation
# with them (NEP 50: Python scalars are "weak").
_WEAK_PARTNERS = {
    np.float32: (float, int),
    np.float64: (float, int),
    np.int32: (int,),
    np.int64: (int,),
}


# NumPy's default integers for small Python ints, made once (np.int_(x) costs a ufunc call).
_SMALL_INTS = {i: np.int_(i) for i in range(-16, 17)}


def _scalar_pair(x, y):
    """``(x, y)`` as two NumPy scalars of the type NumPy's ufuncs would compute in, when
    that is cheap to know (a NumPy scalar with another of its type or a weak Python
    scalar); else ``None``."""
    tx, ty = type(x), type(y)
    if tx is np.ndarray and x.ndim == 0:  # a 0-d array: its scalar (the same dtype)
        x = x[()]
        tx = type(x)
    if ty is np.ndarray and y.ndim == 0:
        y = y[()]
        ty = type(y)
    if tx is ty:
        if tx in _WEAK_PARTNERS:
            return x, y
        if tx is float:
            return np.float64(x), np.float64(y)
        if tx is int:
            ix, iy = _SMALL_INTS.get(x), _SMALL_INTS.get(y)  # outcome codes, mostly
            if ix is not None and iy is not None:
                return ix, iy
            if -(2**62) < x < 2**62 and -(2**62) < y < 2**62:
                return np.int_(x), np.int_(y)
        return None
    partners = _WEAK_PARTNERS.get(tx)
    if partners is not None and ty in partners:
        return x, tx(y)
    partners = _WEAK_PARTNERS.get(ty)
    if partners is not None and tx in partners:
        return ty(x), y
    return None


def _fast_maximum(x, y):
    # Scalars: one comparison (ties and NaN go to np.maximum, for its signed-zero and NaN
    # rules). An array operand goes straight to the ufunc (no scalar checks).
    if type(x) is np.ndarray and x.ndim:
        return np.maximum(x, y)
    pair = _scalar_pair(x, y)
    if pair is not None:
        x, y = pair
        if x > y:
            return x
        if x < y:
            return y
    return np.maximum(x, y)


def _fast_minimum(x, y):
    if type(x) is np.ndarray and x.ndim:
        return np.minimum(x, y)
    pair = _scalar_pair(x, y)
    if pair is not None:
        x, y = pair
        if x < y:
            return x
        if x > y:
            return y
    return np.minimum(x, y)


def _fast_where(condition, x, y):
    # A NumPy/Python bool choosing between scalars: pick one, in the dtype np.where gives.
    # Otherwise np.where, with a NumPy scalar instead of a 0-d array for a 0-d result (what
    # ufuncs return; arithmetic on it afterwards is several times cheaper). Same values.
    tc = type(condition)
    if tc is np.bool_ or tc is bool:
        tx = type(x)
        if tx is int and type(y) is int:  # outcome codes: NumPy's default integer
            out = _SMALL_INTS.get(x if condition else y)
            if out is not None:
                return out
        if tx is type(y) and tx in _WEAK_PARTNERS:  # two NumPy scalars of one type
            return x if condition else y
        pair = _scalar_pair(x, y)
        if pair is not None:
            return pair[0] if condition else pair[1]
    out = np.where(condition, x, y)
    return out[()] if out.ndim == 0 else out


def _fast_stack(arrays, axis=0):
    # axis=-1 on NumPy arrays / scalars of one shape: fill one new array (what np.stack
    # returns, without its expand_dims + concatenate); anything else goes to np.stack.
    if axis != -1:
        return np.stack(arrays, axis=axis)
    first = arrays[0]
    t = type(first)
    if t in _SCALAR_TYPES:
        for a in arrays:  # a loop, not all(<generator>): for two scalars it costs a third
            if type(a) is not t:
                break
        else:
            return np.array(arrays)  # NumPy scalars of one type: their dtype, shape (n,)
    if not all(isinstance(a, np.ndarray | np.generic) for a in arrays):
        return np.stack(arrays, axis=axis)
    shape = first.shape
    if any(a.shape != shape for a in arrays):
        return np.stack(arrays, axis=axis)  # NumPy's own error message
    out = np.empty(shape + (len(arrays),), np.result_type(*arrays))
    for i, a in enumerate(arrays):
        out[..., i] = a
    return out


_SCALAR_TYPES = frozenset({np.float32, np.float64, np.int32, np.int64, np.bool_})


def _fast_roll(a, shift, axis=None):
    if not (isinstance(shift, int) and axis == 0):
        return np.roll(a, shift, axis=axis)
    a = np.asarray(a)
    n = a.shape[0]
    k = (-shift) % n if n else 0
    return np.concatenate((a[k:], a[:k]), axis=0)


def _fast_reshape(a, shape):
    return np.asarray(a).reshape(shape)


def _make_fast_numpy():
    """``numpy`` itself, except for a few reductions and shape helpers whose Python
    wrappers (argument normalisation, ``__array_function__`` dispatch) cost several times
    the arithmetic on the tiny arrays of one vehicle: ``min``/``max``/``sum``/``all``/``any``
    call the ufunc reductions that ``np.min`` etc. end in, ``clip`` is ``minimum(maximum)``,
    ``stack(axis=-1)``, ``roll(axis=0)`` and ``reshape`` are concatenations / views, and
    ``where`` gives a NumPy scalar where NumPy gives a 0-d array. Each returns exactly what
    the NumPy function returns (same values, dtype and shape; the parity tests check it);
    unusual arguments fall through to NumPy."""
    import types

    mod = types.ModuleType("jaxrov.grid.fast_numpy", _make_fast_numpy.__doc__)
    mod.__dict__.update({k: v for k, v in vars(np).items() if not k.startswith("__")})
    mod.min, mod.max, mod.sum = _fast_min, _fast_max, _fast_sum
    mod.all, mod.any, mod.clip = _fast_all, _fast_any, _fast_clip
    mod.stack, mod.roll, mod.reshape = _fast_stack, _fast_roll, _fast_reshape
    mod.where, mod.maximum, mod.minimum = _fast_where, _fast_maximum, _fast_minimum
    return mod


#: What :func:`kernel_namespace` returns for NumPy inputs: ``numpy`` with faster small-array
#: reductions (see :func:`_make_fast_numpy`). Use it exactly like ``numpy``.
fast_numpy = _make_fast_numpy()

# Exact types that are certainly not JAX: checked first, so that NumPy callers pay one set
# lookup per argument instead of a module-name split.
_NUMPY_TYPES = frozenset(
    {np.ndarray, np.float32, np.float64, np.int32, np.int64, np.bool_, float, int, bool, tuple}
    | {type(None)}
)


def kernel_namespace(*arrays):
    """The array module for the kernels of this module and :mod:`jaxrov.task`:
    ``jax.numpy`` when a JAX array or tracer is among the inputs, else :data:`fast_numpy`
    (``numpy`` with cheaper small-array reductions; same results). JAX is imported only when
    a JAX input is present, so NumPy callers never pay for (or depend on) JAX."""
    for a in arrays:
        t = type(a)
        if t in _NUMPY_TYPES:
            continue
        if t.__module__.split(".", 1)[0] in ("jax", "jaxlib"):
            import jax.numpy as jnp

            return jnp
    return fast_numpy


def namespace(*arrays):
    """The array module (``numpy`` or ``jax.numpy``) that the inputs belong to.

    JAX is imported only when a JAX array or tracer is among the inputs, so NumPy callers
    never pay for (or depend on) JAX. Returns the ``numpy`` module itself for NumPy inputs
    (callers may test ``namespace(x) is np``); the kernels here use
    :func:`kernel_namespace`, its faster twin.
    """
    xp = kernel_namespace(*arrays)
    return np if xp is fast_numpy else xp


_CONSTANTS: dict = {}
# The same results keyed by the identity of immutable inputs (tuples, read-only arrays such
# as a CorridorConfig's): one dict lookup instead of hashing their bytes on every call.
# Each entry keeps its inputs alive, so an id in a key cannot be reused by another object.
_CONSTANTS_BY_ID: dict = {}


def _immutable(a) -> bool:
    """Whether ``a`` cannot change while referenced: a tuple of numbers, or a read-only
    array that owns its data. (Not a view: a view made afresh on every call would fill the
    identity cache with entries that never hit.)"""
    if type(a) is tuple:
        return all(type(x) in (float, int) or (type(x) is tuple and _immutable(x)) for x in a)
    return type(a) is np.ndarray and not a.flags.writeable and a.base is None


def _cached_constant(name, fn, *arrays):
    """``fn(*arrays)`` for NumPy constant inputs (a polygon's corners, ray angles), computed
    once per distinct value and kept: these depend only on the configuration, and
    recomputing them was most of a single NumPy step. Immutable inputs (tuples, read-only
    arrays: a config's) are looked up by identity first; otherwise the key is the bytes,
    so an equal array built elsewhere hits the same entry. The result must not be
    modified (arrays come back read-only)."""
    id_key = (name, id(arrays[0])) if len(arrays) == 1 else (name, *map(id, arrays))
    hit = _CONSTANTS_BY_ID.get(id_key)
    if hit is not None:
        return hit[1]
    key = [name]
    for a in arrays:
        if type(a) is tuple:
            key.append(a)
        else:
            a = a if type(a) is np.ndarray else np.asarray(a)
            key.append((a.shape, a.dtype.str, a.tobytes()))
    key = tuple(key)
    out = _CONSTANTS.get(key)
    if out is None:
        if len(_CONSTANTS) > 256:  # a program that builds many configs: start over
            _CONSTANTS.clear()
        out = fn(*(np.asarray(a) for a in arrays))
        for a in out if isinstance(out, tuple) else (out,):
            if isinstance(a, np.ndarray):
                a.setflags(write=False)
        _CONSTANTS[key] = out
    if all(_immutable(a) for a in arrays):
        if len(_CONSTANTS_BY_ID) > 256:
            _CONSTANTS_BY_ID.clear()
        _CONSTANTS_BY_ID[id_key] = (arrays, out)  # holds the inputs: their ids stay theirs
    return out


def _offset_rows(offsets_rad):
    """``(K, 2)`` rows ``(cos a, sin a)`` and ``(-sin a, cos a)`` of constant offsets
    ``a``: a heading's rotation of the unit vectors is ``cos h * first + sin h * second``
    (the same float32 operations as rotating the components one by one)."""
    off = np.asarray(offsets_rad, dtype=np.float64)
    ca, sa = np.cos(off).astype(np.float32), np.sin(off).astype(np.float32)
    return np.stack([ca, sa], axis=-1), np.stack([-sa, ca], axis=-1)


def unit_vectors(angle_rad):
    """Unit vectors ``(..., 2)`` (north, east) of headings ``angle_rad`` ``(...)``."""
    xp = kernel_namespace(angle_rad)
    return xp.stack([xp.cos(angle_rad), xp.sin(angle_rad)], axis=-1)


def rotated_unit_vectors(heading_rad, offsets_rad):
    """Unit vectors ``(..., K, 2)`` of ``heading_rad[..., None] + offsets_rad``.

    ``offsets_rad`` ``(K,)`` are usually constants (grid directions, ray angles): their
    cosines and sines are then computed once in NumPy and rotated by the heading, so a
    batch pays one ``cos``/``sin`` per vehicle instead of one per ray.
    """
    xp = kernel_namespace(heading_rad, offsets_rad)
    return rotated_directions(xp, heading_rad, offsets_rad)


def rotated_directions(xp, heading_rad, offsets_rad):
    """:func:`rotated_unit_vectors`: the offsets' rows turned by the heading, three
    operations on the ``(..., K, 2)`` directions (the kernels below take them whole)."""
    ch, sh = xp.cos(heading_rad), xp.sin(heading_rad)
    if xp is fast_numpy and kernel_namespace(offsets_rad) is fast_numpy:
        cs, sc = _cached_constant("offset_rows", _offset_rows, offsets_rad)
        if getattr(ch, "ndim", 0):
            return ch[..., None, None] * cs + sh[..., None, None] * sc
        return xp.asarray(ch) * cs + xp.asarray(sh) * sc  # one vehicle: 0-d arrays
    # JAX: the components (XLA fuses them; its contraction of a - b differs from a + (-b)
    # in the last bit, and the nominal world is pinned bit for bit), then stacked.
    if kernel_namespace(offsets_rad) is fast_numpy:
        cs, _ = _cached_constant("offset_rows", _offset_rows, offsets_rad)
        ca, sa = cs[:, 0], cs[:, 1]
    else:  # traced offsets: same maths, computed in the graph
        ca, sa = xp.cos(offsets_rad), xp.sin(offsets_rad)
    ch, sh = ch[..., None], sh[..., None]
    return xp.stack([ch * ca - sh * sa, sh * ca + ch * sa], axis=-1)


def _dot2(xp, u, w):
    """Dot products ``(..., R, N)`` of 2-vectors: the rows of ``u`` ``(..., R, 2)`` with the
    columns of ``w`` ``(..., 2, N)``.

    The same sum of two products on both backends, computed the way each is fastest at:
    NumPy one ``matmul`` (on one vehicle's small arrays three broadcast operations cost
    about three times as much); JAX the products and their sum elementwise, which XLA fuses
    (a batched 2-term contraction is slower there). The last bit may differ between them (a
    fused multiply-add), as NumPy and XLA results already may."""
    if xp is fast_numpy:
        return u @ w
    return u[..., :, 0:1] * w[..., 0:1, :] + u[..., :, 1:2] * w[..., 1:2, :]


def as_column(xp, a):
    """``a`` ``(...)`` as ``(..., 1)``, to broadcast against ``(..., K)``; a 0-d ``a`` (one
    vehicle) as a 0-d array, which NumPy combines with an array about twice as fast as a
    1-element array or a NumPy scalar."""
    return xp.asarray(a) if getattr(a, "ndim", 0) == 0 else a[..., None]


def xy_components(points):
    """The components ``points[..., 0], points[..., 1]`` of points ``(..., 2)``; of one point
    ``(2,)``, its two elements as scalars (the same values: NumPy arithmetic on its scalars is
    about twice as fast as on the 0-d arrays ``[..., 0]`` gives)."""
    if points.ndim == 1:
        return points[0], points[1]
    return points[..., 0], points[..., 1]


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
    xp = kernel_namespace(origin, direction, centres, radii)
    return _ray_circle_hit_u(xp, origin, direction, centres, radii)


def _ray_circle_hit_u(xp, origin, u, centres, radii):
    """:func:`ray_circle_hit` with its arguments as they are: origin ``(..., 2)``,
    directions ``u`` ``(..., R, 2)``, centres ``(..., N, 2)``, radii ``(..., N)``."""
    w = origin[..., :, None] - centres.swapaxes(-1, -2)  # (..., 2, N): centre -> origin
    wx, wy = w[..., 0, :], w[..., 1, :]
    b = _dot2(xp, u, w)  # (..., R, N): w . u
    c = wx * wx + wy * wy - radii * radii  # (..., N): |w|^2 - r^2
    disc = b * b - _row(c)
    zero = const_like(0.0, disc)
    # Roots t^2 + 2 b t + c = 0 (the clamp keeps a missed circle's finite). A circle is met
    # ahead when its far root is >= 0, at its near root, or at 0 when the origin is inside
    # or on it (near root <= 0 <= far root): one clamp, no separate inside test.
    root = xp.sqrt(xp.maximum(disc, zero))
    hits = (disc >= zero) & (root >= b)  # far root -b + root >= 0
    t = xp.maximum(-b - root, zero)
    return xp.min(t, axis=-1, initial=NO_HIT, where=hits)  # none (or N = 0): inf


def _row(a):
    """``a`` ``(..., N)`` as ``(..., 1, N)`` for broadcasting against ``(..., R, 1)``; a 1-D
    ``a`` broadcasts as it is (no view to make)."""
    return a if a.ndim == 1 else a[..., None, :]


def segment_circle_hit(start, end, centres, radii):
    """Whether the straight segment ``start -> end`` touches any circle.

    This is the swept-path test (no tunnelling through thin obstacles between two
    positions): the segment's closest point to each centre, clamped to its ends, lies within
    the radius (a tangent segment touches; a zero-length segment is its point). The test of
    :func:`segment_circle_clearance` ``<= 0``, without its square roots. Shapes: ``start``,
    ``end`` ``(..., 2)``; ``centres`` ``(..., N, 2)``; ``radii`` ``(..., N)``. Returns
    ``(...)`` bool.
    """
    xp = kernel_namespace(start, end, centres, radii)
    return segment_circle_hit_xy(xp, *xy_components(start), *xy_components(end), centres, radii)


def segment_circle_hit_xy(xp, sx, sy, ex, ey, centres, radii):
    """:func:`segment_circle_hit` from the end points' components ``(...)``."""
    ox, oy = _segment_offsets_xy(xp, sx, sy, ex, ey, centres)
    return xp.any(ox * ox + oy * oy <= radii * radii, axis=-1)


def _segment_offsets_xy(xp, sx, sy, ex, ey, centres):
    """From each centre's closest point on the segment ``(sx, sy) -> (ex, ey)`` (components
    ``(...)``) to the centre: ``(ox, oy)`` ``(..., N)``; a zero-length segment is its point."""
    dx, dy = ex - sx, ey - sy
    len2 = as_column(xp, xp.maximum(dx * dx + dy * dy, const_like(1e-12, dx)))
    dx, dy = as_column(xp, dx), as_column(xp, dy)
    wx = centres[..., 0] - as_column(xp, sx)  # (..., N): from the start to each centre
    wy = centres[..., 1] - as_column(xp, sy)
    # Parameter of the closest point along the segment, clamped to its ends.
    s = xp.clip((wx * dx + wy * dy) / len2, const_like(0.0, wx), const_like(1.0, wx))
    return wx - s * dx, wy - s * dy


def circle_clearance(points, centres, radii):
    """Signed clearance ``min_i(|p - c_i| - r_i)`` in metres; negative inside a circle.

    ``points`` ``(..., 2)``; ``centres`` ``(..., N, 2)``; ``radii`` ``(..., N)``.
    Returns ``(...)``.
    """
    xp = kernel_namespace(points, centres, radii)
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
    xp = kernel_namespace(origin, direction, vertices)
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


def _convex_halfplanes(vertices):
    """Outward unit normals ``n`` ``(V, 2)`` and offsets ``n_i . a_i`` ``(V,)`` of a convex
    polygon's sides, computed in float64 and returned in the corners' float dtype (float32 at
    least: a config's workspace gives float32, a float64 geofence float64)."""
    dt = np.result_type(np.asarray(vertices).dtype, np.float32)
    v = np.asarray(vertices, dtype=np.float64)
    e = np.roll(v, -1, axis=0) - v
    sign = np.sign(float(signed_area(v)))
    n = sign * np.stack([e[:, 1], -e[:, 0]], axis=-1) / np.linalg.norm(e, axis=-1, keepdims=True)
    off = np.sum(n * v, axis=-1)  # n_i . a_i
    return n.astype(dt), off.astype(dt)


def _convex_halfplanes_rows(vertices):
    """:func:`_convex_halfplanes` as ``(normals (2, V), offsets (V,))``: one row of north
    and one of east components (each contiguous)."""
    n, off = _convex_halfplanes(vertices)
    return np.ascontiguousarray(n.T), off


def _halfplanes(xp, vertices):
    """A convex polygon's sides as ``(normals, offsets)``: outward unit normals ``n_i`` as
    rows of north and east components ``(2, V)``, and ``n_i . a_i`` ``(V,)``; a NumPy
    polygon's (the workspace) computed once."""
    if kernel_namespace(vertices) is fast_numpy:
        return _cached_constant("halfplanes", _convex_halfplanes_rows, vertices)
    # traced corners: the same sides, in the graph
    e = xp.roll(vertices, -1, axis=0) - vertices
    sign = xp.sign(_shoelace(vertices))
    length = xp.sqrt(e[:, 0] * e[:, 0] + e[:, 1] * e[:, 1])
    n0, n1 = sign * e[:, 1] / length, -sign * e[:, 0] / length
    return xp.stack([n0, n1]), n0 * vertices[:, 0] + n1 * vertices[:, 1]


def _side_distances(xp, px, py, normals, off):
    """``d_i = n_i . a_i - n_i . p`` ``(..., V)`` of the sides :func:`_halfplanes` gives: how
    far the point ``px, py`` ``(...)`` lies inside each side; all ``>= 0`` inside."""
    return off - (as_column(xp, px) * normals[0] + as_column(xp, py) * normals[1])


#: How far outside a side (metres) a point still counts as on it (rounding, not slack).
_INSIDE_TOLERANCE_M = 1e-9


def _inside_from_distances(xp, d):
    """Inside the polygon, from :func:`_side_distances` ``(..., V)``: inside every side, up to
    rounding (the nearest side decides; for NumPy a count of the sides passed is cheaper than
    their minimum)."""
    return xp.all(d >= const_like(-_INSIDE_TOLERANCE_M, d), axis=-1)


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
    xp = kernel_namespace(origin, direction)
    return ray_convex_exit_u(xp, origin, direction, vertices)


def ray_convex_exit_u(xp, origin, u, vertices, inside=None):
    """:func:`ray_convex_exit_distance` with its arguments as they are (directions ``u``
    ``(..., R, 2)``). ``inside`` ``(...)``: what :func:`point_in_convex_polygon` says of the
    origin, when the caller has it already (the outcome check of the step that led there);
    ``None`` computes it."""
    normals, off = _halfplanes(xp, vertices)
    d_side = _side_distances(xp, *xy_components(origin), normals, off)  # (..., V), >= 0 inside
    toward = _dot2(xp, u, normals)  # (..., R, V): n_i . u
    # Inside as the outcome check decides it (point_in_convex_polygon: the same distances
    # and tolerance), so a point on a side within rounding does not read as outside here
    # while the episode goes on. There d_i may be a hair below 0: that side's rays read 0.
    zero = const_like(0.0, d_side)
    d = xp.maximum(d_side, zero)
    eps = const_like(1e-12, toward)
    moving_out = toward > eps
    # Only the sides ahead count (the masked minimum): the others may divide by anything
    # positive (no division by 0 or a negative, no warning), so a maximum, not a select.
    t = _row(d) / xp.maximum(toward, eps)
    exit_t = xp.min(t, axis=-1, initial=NO_HIT, where=moving_out)  # over the sides ahead
    if inside is True:  # known inside (a Python flag): nothing to select
        return exit_t
    if inside is None:
        inside = _inside_from_distances(xp, d_side)
    return xp.where(as_column(xp, inside), exit_t, zero)


def signed_area(vertices):
    """Shoelace signed area of a polygon ``(V, 2)``: positive when the corners run
    counter-clockwise in the (north, east) plane."""
    xp = kernel_namespace(vertices)
    if xp is fast_numpy:  # a NumPy polygon is a constant (the workspace): computed once
        return _cached_constant("signed_area", _shoelace, vertices)
    return _shoelace(vertices)


def _shoelace(vertices):
    xp = kernel_namespace(vertices)
    return 0.5 * xp.sum(_cross(vertices, xp.roll(vertices, -1, axis=0)))


def point_in_convex_polygon(points, vertices):
    """Whether points ``(..., 2)`` lie inside (or on) a convex polygon ``(V, 2)``.

    Works for either corner orientation. Returns ``(...)`` bool.
    """
    xp = kernel_namespace(points, vertices)
    return inside_convex_xy(xp, *xy_components(points), vertices)


def inside_convex_xy(xp, px, py, vertices):
    """:func:`point_in_convex_polygon` on components ``px, py`` ``(...)``: inside every
    side, up to rounding."""
    return _inside_from_distances(xp, _side_distances(xp, px, py, *_halfplanes(xp, vertices)))


def line_distance(points, a, b):
    """Signed distance from points ``(..., 2)`` to the infinite line through ``a`` and
    ``b`` (``(2,)`` each), positive on the left of ``a -> b`` in the (north, east) plane."""
    xp = kernel_namespace(points, a, b)
    e = b - a
    return _cross(e, points - a) / xp.sqrt(xp.sum(e * e))


def _inward_signs(entry_a, entry_b, exit_a, exit_b):
    """Signs that make the distances to the entry and exit lines positive inside."""
    xp = kernel_namespace(entry_a, entry_b, exit_a, exit_b)
    inward_in = xp.sign(line_distance(0.5 * (exit_a + exit_b), entry_a, entry_b))
    inward_out = xp.sign(line_distance(0.5 * (entry_a + entry_b), exit_a, exit_b))
    return inward_in, inward_out


def _progress_sides(entry_a, entry_b, exit_a, exit_b):
    """:func:`_inward_signs`, then each side's vector ``b - a`` and length, as
    :func:`line_distance` computes them, and the sides' first corners; as NumPy scalars
    ``(sign_in, sign_out, e_in_x, e_in_y, len_in, e_out_x, e_out_y, len_out, a_in_x, a_in_y,
    a_out_x, a_out_y)``."""
    e_in, e_out = entry_b - entry_a, exit_b - exit_a
    len_in, len_out = np.sqrt(np.sum(e_in * e_in)), np.sqrt(np.sum(e_out * e_out))
    inward_in, inward_out = _inward_signs(entry_a, entry_b, exit_a, exit_b)
    return (inward_in, inward_out, e_in[0], e_in[1], len_in, e_out[0], e_out[1], len_out) + (
        entry_a[0],
        entry_a[1],
        exit_a[0],
        exit_a[1],
    )


def corridor_progress(points, entry_a, entry_b, exit_a, exit_b):
    """Normalised progress ``p in [0, 1]`` from the entry side to the exit side.

    ``p = d_entry / (d_entry + d_exit)`` with ``d`` the distances to the two side lines,
    signed positive towards the corridor; in a rectangle this is the plain projection on
    the corridor axis, and for any convex quadrilateral it is 0 on the entry side and 1 on
    the exit side. Behind the entry line it is 0 and beyond the exit line 1 (the signs make
    it clip there instead of folding back).
    """
    xp = kernel_namespace(points, entry_a, exit_a)
    if kernel_namespace(entry_a, entry_b, exit_a, exit_b) is fast_numpy:  # constant sides
        # The sides' directions and lengths too: line_distance's own arithmetic on them,
        # done once (the same float32 values it would compute on every call).
        (s_in, s_out, ei_x, ei_y, len_in, eo_x, eo_y, len_out, ai_x, ai_y, ao_x, ao_y) = (
            _cached_constant("progress_sides", _progress_sides, entry_a, entry_b, exit_a, exit_b)
        )
        px, py = xy_components(points)
        # _cross(e, points - a) / |e|, componentwise (the same float operations)
        d_in = s_in * ((ei_x * (py - ai_y) - ei_y * (px - ai_x)) / len_in)
        d_out = s_out * ((eo_x * (py - ao_y) - eo_y * (px - ao_x)) / len_out)
    else:
        inward_in, inward_out = _inward_signs(entry_a, entry_b, exit_a, exit_b)
        d_in = inward_in * line_distance(points, entry_a, entry_b)
        d_out = inward_out * line_distance(points, exit_a, exit_b)
    return xp.clip(
        d_in / xp.maximum(d_in + d_out, const_like(1e-12, d_in)),
        const_like(0.0, d_in),
        const_like(1.0, d_in),
    )


def segments_intersect(p0, p1, a, b):
    """Whether segments ``p0 -> p1`` (``(..., 2)``) and ``a -> b`` (``(2,)``) intersect."""
    xp = kernel_namespace(p0, p1, a, b)
    return segments_intersect_xy(
        xp, *xy_components(p0), *xy_components(p1), *xy_components(a), *xy_components(b)
    )


def segments_intersect_xy(xp, p0x, p0y, p1x, p1y, ax, ay, bx, by):
    """:func:`segments_intersect` from the end points' components ``(...)``."""
    # Componentwise: d = p1 - p0, e = b - a, ap = a - p0 and their cross products.
    dx, dy = p1x - p0x, p1y - p0y
    ex, ey = bx - ax, by - ay
    denom = dx * ey - dy * ex
    # Not parallel (built-in abs and no inversion: on one segment's scalars a NumPy ufunc
    # costs several times the comparison).
    crossing = abs(denom) >= 1e-12
    safe = xp.where(crossing, denom, const_like(1.0, denom))
    apx, apy = ax - p0x, ay - p0y
    t = (apx * ey - apy * ex) / safe
    s = (apx * dy - apy * dx) / safe
    return crossing & (t >= 0.0) & (t <= 1.0) & (s >= 0.0) & (s <= 1.0)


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
    xp = kernel_namespace(position, heading_rad, centres, directions_rad, distances_m)
    u = rotated_directions(xp, heading_rad, directions_rad)
    return occupancy_grid_u(xp, position, u, centres, radii, distances_m)


def occupancy_grid_u(xp, position, u, centres, radii, distances_m):
    """:func:`occupancy_grid` along given unit vectors ``u`` ``(..., K, 2)``."""
    t = _ray_circle_hit_u(xp, position, u, centres, radii)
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


def segment_circle_clearance(start, end, centres, radii):
    """Signed clearance ``min_i(dist(segment, c_i) - r_i)`` of the straight segment
    ``start -> end`` from circles, metres; ``<= 0`` exactly when the segment touches a circle
    (the continuous counterpart of :func:`segment_circle_hit`, for ranking how close a swept
    step comes, e.g. by the safety shield).

    ``start``, ``end`` ``(..., 2)``; ``centres`` ``(..., N, 2)``; ``radii`` ``(..., N)``.
    Returns ``(...)``; ``inf`` when there are no circles. A zero-length segment is a point.
    """
    xp = kernel_namespace(start, end, centres, radii)
    ox, oy = _segment_offsets_xy(xp, *xy_components(start), *xy_components(end), centres)
    return xp.min(xp.sqrt(ox * ox + oy * oy) - radii, axis=-1, initial=NO_HIT)


def inward_normal(a, b, vertices) -> np.ndarray:
    """Unit normal of the side ``a -> b`` of the convex polygon ``vertices`` ``(V, 2)`` that
    points into the polygon (towards its vertex mean). NumPy constants; float64 ``(2,)``."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    e = (b - a) / np.linalg.norm(b - a)
    n = np.array([-e[1], e[0]])
    centre = np.asarray(vertices, np.float64).mean(axis=0)
    return n if np.dot(centre - a, n) > 0 else -n


def along_ray_clearance(origin, heading_rad, centres, radii, lengths_m, points_m):
    """Clearances from circles along one straight ray, sharing one projection of the centres.

    The ray starts at ``origin`` ``(..., 2)`` NED metres along ``heading_rad`` ``(...)``
    (unit vector ``u``; ``v`` is ``u`` turned 90 degrees to starboard). Returned:

    * ``segments`` ``(..., J)``: ``min_i(dist(segment, c_i) - r_i)`` of the segments
      ``origin -> origin + lengths_m[j] * u`` (``lengths_m`` ``(J,)`` constants >= 0; as
      :func:`segment_circle_clearance`, a zero length is the point ``origin``);
    * ``points`` ``(..., P)``: ``min_i(|p - c_i| - r_i)`` of the points
      ``p = origin + f_p u + s_p v`` for ``points_m`` ``(P, 2)`` constants ``(f_p, s_p)``
      (forward, starboard) metres in the ray's frame.

    ``centres`` ``(..., N, 2)``, ``radii`` ``(..., N)``; ``inf`` when there are no circles.
    In the ray's frame a centre is ``(t, q)`` (along, across): a segment of length ``l`` is at
    ``sqrt(q^2 + (t - clip(t, 0, l))^2)`` and a point ``(a, b)`` at
    ``sqrt((t - a)^2 + (q - b)^2)``, so many segments and points along one ray (the safety
    shield's backup manoeuvres) cost two products per centre and then one root each.
    """
    xp = namespace(origin, heading_rad, centres, radii)
    lengths = np.asarray(lengths_m, np.float32).reshape(-1)
    pts_m = np.asarray(points_m, np.float32).reshape(-1, 2)
    ch, sh = xp.cos(heading_rad)[..., None], xp.sin(heading_rad)[..., None]  # (..., 1)
    wx = centres[..., 0] - origin[..., 0, None]  # (..., N)
    wy = centres[..., 1] - origin[..., 1, None]
    t = (wx * ch + wy * sh)[..., None, :]  # (..., 1, N) along the ray
    q = (wy * ch - wx * sh)[..., None, :]  # across it, positive to starboard
    r = radii[..., None, :]
    # Reduced over the circles, the last axis (measured: under vmap in JAX this beats a
    # Python loop over the circles by 1.6x on CPU; in NumPy it is one operation each).
    e = t - xp.clip(t, 0.0, lengths[:, None])  # (..., J, N)
    seg = xp.min(xp.sqrt(q * q + e * e) - r, axis=-1, initial=NO_HIT)
    dt = t - pts_m[:, 0, None]  # (..., P, N)
    dq = q - pts_m[:, 1, None]
    pts = xp.min(xp.sqrt(dt * dt + dq * dq) - r, axis=-1, initial=NO_HIT)
    return seg, pts


# ---- cost-to-go field: geodesic distance to the gate around the obstacles ----------------
#: Cost-to-go of a cell the vehicle cannot be in (inside an inflated obstacle, outside the
#: workspace, or cut off from the gate), metres: more than any geodesic distance in a site
#: of tens of metres.
FIELD_BLOCKED_M = 100.0


def _field_cells(workspace, resolution_m):
    """Cell centres ``(H, W, 2)`` of the cost-to-go grid over the workspace's bounding box
    (NumPy float32, read-only) and its first cell ``(2,)``: cell ``(i, j)`` is at
    ``lo + resolution_m * (i, j)``."""
    ws = np.asarray(workspace, np.float64)
    lo, hi = ws.min(axis=0), ws.max(axis=0)
    n = np.floor((hi - lo) / resolution_m + 1e-9).astype(int) + 1
    gx = lo[0] + resolution_m * np.arange(n[0])
    gy = lo[1] + resolution_m * np.arange(n[1])
    cells = np.stack(np.meshgrid(gx, gy, indexing="ij"), axis=-1).astype(np.float32)
    lo = lo.astype(np.float32)
    cells.setflags(write=False)
    lo.setflags(write=False)
    return cells, lo


def field_shape(workspace, resolution_m) -> tuple[int, int]:
    """``(H, W)`` of :func:`path_field`'s grid."""
    return _field_cells(workspace, resolution_m)[0].shape[:2]


def _field_seed(workspace, gate, resolution_m):
    """The grid's cells inside the workspace ``(H, W)`` bool and their distances to the gate
    segment ``(H, W)`` float32 (NumPy constants of the configuration)."""
    cells, _ = _field_cells(workspace, resolution_m)
    normals, off = _convex_halfplanes_rows(np.asarray(workspace, np.float32))
    d_side = off - (cells[..., 0:1] * normals[0] + cells[..., 1:2] * normals[1])
    inside = np.all(d_side >= -_INSIDE_TOLERANCE_M, axis=-1)
    d_gate = point_segment_distance(cells, np.asarray(gate, np.float32)).astype(np.float32)
    return inside, d_gate


def _field_wall_distance(workspace, gate, resolution_m):
    """Each cell's distance to the workspace's walls ``(H, W)`` float32 (a NumPy constant of
    the configuration): the entry and lateral sides and the exit side outside the gate (what
    the vehicle must not cross), not the gate."""
    cells, _ = _field_cells(workspace, resolution_m)
    ws = np.asarray(workspace, np.float32)
    g = np.asarray(gate, np.float32)
    near2 = np.argmin(np.linalg.norm(g - ws[2], axis=-1))  # the gate end nearer corner 2
    # One polyline from the gate's far end round the walls to its near end.
    walls = np.stack([g[1 - near2], ws[3], ws[0], ws[1], ws[2], g[near2]])
    return point_segment_distance(cells, walls).astype(np.float32)


def path_field(
    workspace,
    gate,
    centres,
    radii,
    resolution_m,
    max_iterations,
    clearance_m: float = 0.0,
    clearance_gain: float = 0.0,
):
    """Geodesic distance (metres) from each cell of a grid over the workspace to the exit
    gate, around the circles ``centres`` ``(N, 2)``, ``radii`` ``(N,)`` (already inflated
    by any safety radius): ``(H, W)`` float32 (:func:`field_shape`).

    A cell is free when its centre lies inside the workspace and outside every circle.
    Free cells within one cell of the gate segment start at their distance to it; the rest
    is relaxed over the 8 neighbours (steps of ``resolution_m`` and ``sqrt(2)`` times it,
    so an octile distance, within 8 % of the Euclidean) until nothing changes or
    ``max_iterations`` rounds of sweeps (static) have run (:func:`_relax_field`). Cells
    not free, or not reached, hold :data:`FIELD_BLOCKED_M`. NumPy or jax.numpy, picked
    from the obstacles (the same sweeps, so the same values).

    ``clearance_m`` > 0 (static) weighs the distance by clearance, a costmap: a cell whose
    centre is ``c`` metres from the nearest circle or wall (:func:`_field_wall_distance`)
    costs ``1 + clearance_gain * max(0, 1 - c / clearance_m)`` per metre, a move the mean of
    its two cells', so the field goes round through wide gaps unless a narrow one saves
    more than its cost. 0 (the default): the plain distance, unchanged."""
    xp = kernel_namespace(centres, radii)
    cells_np, _ = _field_cells(workspace, resolution_m)
    inside, d_gate = _cached_constant(
        f"field_seed_{resolution_m!r}",
        lambda ws, g: _field_seed(ws, g, resolution_m),
        np.asarray(workspace, np.float32),
        np.asarray(gate, np.float32),
    )
    cells = xp.asarray(cells_np)
    dx = cells[..., 0:1] - centres[:, 0]  # (H, W, N)
    dy = cells[..., 1:2] - centres[:, 1]
    d2 = dx * dx + dy * dy
    free = xp.asarray(inside) & xp.all(d2 > radii * radii, axis=-1)
    blocked = xp.asarray(np.float32(FIELD_BLOCKED_M))
    d = xp.where(free & xp.asarray(d_gate <= resolution_m), xp.asarray(d_gate), blocked)
    step, diag = np.float32(resolution_m), np.float32(resolution_m * math.sqrt(2.0))
    h, w = d.shape
    moves = (
        (0, 1, step), (2, 1, step), (1, 0, step), (1, 2, step),
        (0, 0, diag), (0, 2, diag), (2, 0, diag), (2, 2, diag),
    )  # fmt: skip
    if clearance_m > 0:
        walls = _cached_constant(
            f"field_walls_{resolution_m!r}",
            lambda ws, g: _field_wall_distance(ws, g, resolution_m),
            np.asarray(workspace, np.float32),
            np.asarray(gate, np.float32),
        )
        to_circle = xp.min(xp.sqrt(d2) - radii, axis=-1)
        clear = xp.minimum(to_circle, xp.asarray(walls))
        weight = 1.0 + np.float32(clearance_gain) * xp.clip(
            1.0 - clear / np.float32(clearance_m), 0.0, 1.0
        )
        wp = xp.pad(weight, 1, mode="edge")
        moves = tuple(
            (i, j, cost * 0.5 * (weight + wp[i : i + h, j : j + w])) for i, j, cost in moves
        )

    return _relax_field(xp, d, free, {(i, j): c for i, j, c in moves}, blocked, max_iterations)


def _relax_field(xp, d, free, cost, blocked, max_rounds):
    """Relax the field ``d`` ``(H, W)`` over the free cells until nothing changes (or
    ``max_rounds`` rounds, static): Gauss-Seidel in four directional sweeps a round, up and
    down the rows, then left and right along the columns, each line from the line just
    updated. A sweep carries a distance along any path whose moves all go its way (a
    straight move and its two diagonals), so a round carries it round a corner or two;
    random layouts converge in 2 to 4 rounds where relaxing all cells at once (Jacobi)
    took one round per cell of the longest path. Both end at the same fixed point, the
    least path sum over the moves. ``cost[(i, j)]`` the cost of reaching a cell from its
    neighbour ``(r + i - 1, c + j - 1)``: a scalar or ``(H, W)``."""
    h, w = d.shape
    c = {k: xp.broadcast_to(xp.asarray(v, np.float32), (h, w)) for k, v in cost.items()}
    ups = (c[(2, 0)], c[(2, 1)], c[(2, 2)])  # from row r + 1, along the row's cells
    downs = (c[(0, 0)], c[(0, 1)], c[(0, 2)])  # from row r - 1
    lefts = (c[(0, 2)].T, c[(1, 2)].T, c[(2, 2)].T)  # from column c + 1, along its cells
    rights = (c[(0, 0)].T, c[(1, 0)].T, c[(2, 0)].T)  # from column c - 1
    free_t = free.T

    if xp is fast_numpy:

        def sweep(x, f, costs, reverse):  # each line in place from the one before it
            out = np.array(x)
            c0, c1, c2 = costs
            order = range(len(x) - 1, -1, -1) if reverse else range(len(x))
            prev = None
            for r in order:
                best = out[r]
                if prev is not None:
                    np.minimum(best, prev + c1[r], out=best)
                    np.minimum(best[1:], prev[:-1] + c0[r, 1:], out=best[1:])
                    np.minimum(best[:-1], prev[1:] + c2[r, :-1], out=best[:-1])
                    best[~f[r]] = blocked
                prev = best
            return out

    else:
        import jax

        def sweep(x, f, costs, reverse):
            def body(prev, xs):  # one line from the one before it
                here, free_here, c0, c1, c2 = xs
                n = here.shape[0]
                p = xp.pad(prev, 1, constant_values=blocked)
                best = xp.minimum(here, p[0:n] + c0)
                best = xp.minimum(best, p[1 : n + 1] + c1)
                new = xp.where(free_here, xp.minimum(best, p[2 : n + 2] + c2), blocked)
                return new, new

            first = xp.full((x.shape[1],), blocked, np.float32)
            return jax.lax.scan(body, first, (x, f, *costs), reverse=reverse)[1]

    def one_round(d):
        d = sweep(sweep(d, free, ups, True), free, downs, False)
        return sweep(sweep(d.T, free_t, lefts, True), free_t, rights, False).T

    if xp is fast_numpy:
        for _ in range(max_rounds):
            new = one_round(d)
            if np.array_equal(new, d):
                break
            d = new
        return d

    def more(carry):
        d, prev, k = carry
        return (k < max_rounds) & xp.any(d != prev)

    def body(carry):
        d, _, k = carry
        return one_round(d), d, k + 1

    return jax.lax.while_loop(more, body, (one_round(d), d, 1))[0]


class PooledField(NamedTuple):
    """A field read from a table by index: ``table[index]`` when ``index >= 0``, else
    ``own``. ``own`` ``(H, W)``, ``table`` ``(P, H, W)``, ``index`` ``()`` int32. What a JAX
    env whose auto-reset draws layouts from a pool carries instead of the field itself:
    reading the few cells a step needs from the pool's table costs far less than gathering
    and selecting a whole field per environment at every step."""

    own: object
    table: object
    index: object

    @property
    def shape(self):
        return self.own.shape


def _field_cells_at(field, xp, i, j):
    """``field[i, j]`` of a field ``(H, W)`` or a :class:`PooledField`."""
    if type(field) is PooledField:
        pooled = field.table[xp.maximum(field.index, 0), i, j]
        return xp.where(field.index >= 0, pooled, field.own[i, j])
    return field[i, j]


def path_field_at(field, points, workspace, resolution_m, free_corners: bool = False):
    """Bilinear value of a :func:`path_field` ``(H, W)`` (or a :class:`PooledField`) at
    points ``(..., 2)``: ``(...)``. Points off the grid read its nearest edge.

    ``free_corners``: interpolate over the cell's free corners only (their bilinear weights
    renormalised), :data:`FIELD_BLOCKED_M` when all four are blocked: a point beside an
    obstacle reads the cost-to-go of the free water around it, not a mix with the 100 m of
    a blocked corner."""
    xp = kernel_namespace(field.own if type(field) is PooledField else field, points)
    _, lo = _field_cells(workspace, resolution_m)
    h, w = field.shape[-2], field.shape[-1]
    f = (points - xp.asarray(lo)) / np.float32(resolution_m)
    fx = xp.clip(f[..., 0], np.float32(0.0), np.float32(h - 1))
    fy = xp.clip(f[..., 1], np.float32(0.0), np.float32(w - 1))
    i0 = xp.minimum(xp.floor(fx), np.float32(h - 2))
    j0 = xp.minimum(xp.floor(fy), np.float32(w - 2))
    ax, ay = fx - i0, fy - j0
    i0, j0 = i0.astype(np.int32), j0.astype(np.int32)
    v00, v01 = _field_cells_at(field, xp, i0, j0), _field_cells_at(field, xp, i0, j0 + 1)
    v10, v11 = _field_cells_at(field, xp, i0 + 1, j0), _field_cells_at(field, xp, i0 + 1, j0 + 1)
    one = np.float32(1.0)
    if not free_corners:
        return (one - ax) * ((one - ay) * v00 + ay * v01) + ax * ((one - ay) * v10 + ay * v11)
    blocked = np.float32(FIELD_BLOCKED_M)
    weights = ((one - ax) * (one - ay), (one - ax) * ay, ax * (one - ay), ax * ay)
    values = (v00, v01, v10, v11)
    w = [xp.where(v < blocked, wi, np.float32(0.0)) for wi, v in zip(weights, values, strict=True)]
    total = w[0] + w[1] + w[2] + w[3]
    value = w[0] * v00 + w[1] * v01 + w[2] * v10 + w[3] * v11
    return xp.where(total > 0, value / xp.maximum(total, np.float32(1e-12)), blocked)
