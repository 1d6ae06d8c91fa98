"""The harbour's disturbances, written once for NumPy and JAX.

The paper attributes the gap between its simulated and real trajectories to "noise inherent
to acoustic positioning" and the "dynamic uncertainties of the vehicle in the harbour
environment" (section "Sea Experiments", "Results"). This module models both, as pure
functions on small pytrees, so one compiled program trains over a *distribution* of
conditions and an evaluation sweep over one value does not recompile:

* :class:`DisturbanceParams` holds *ranges* (``(lo, hi)`` float32 pairs) and a few scalars,
  every one a traced leaf; the defaults are all zero / off (and today's 10 obstacles of
  0.75-2 m), i.e. the noiseless paper world.
* :func:`sample_episode` draws one episode's conditions (:class:`EpisodeDisturbance`):
  obstacle count, fix noise level, bias, outlier and dropout rates, current, speed factor.
* :func:`step_fix` turns the true pose into what the positioning system reports at one
  decision (a USBL-like position fix and a compass heading) and whether the fix is fresh.
* :func:`drift` moves the vehicle truly: the commanded turn and step with a heading
  execution error, a speed mismatch and the current (optionally slowly varying).
* :func:`obstacle_mask` / :func:`mask_obstacles` pad a variable obstacle count to a static
  ``k_pad`` (inactive slots are parked far outside the workspace with radius 0).

One formula for both array libraries: every random function exists as ``*_from_draws``,
taking pre-drawn uniforms in ``[0, 1)`` (normals are made from them by Box-Muller inside the
formula), and as a thin wrapper that draws them from a JAX key or a ``np.random.Generator``.
So NumPy/JAX parity is tested from identical draws, and NumPy callers (the vehicle, the NumPy
simulator) never import JAX. The formulas broadcast over leading batch dimensions and use no
Python control flow on values, so they jit and vmap.

Why a ``NamedTuple`` for the parameter pytrees (not a ``flax.struct.dataclass``): JAX treats
named tuples as pytrees natively, with no registration, so there is no import-order trap and
no JAX import on the NumPy side; they are immutable and their field names appear in JAX key
paths. The price is tuple semantics (``==`` on two of them compares arrays: use
:func:`as_dict`); build and change them with :func:`make_params` / :func:`replace`, which
normalise every leaf to float32 (int32 for counts) so a jitted function sees the same
abstract leaves, hence compiles once, whatever the values.

Ranges (``robust_params`` proposes the training distribution; the reason for each is in its
docstring): a Water Linked Underwater GPS-class USBL on a BlueROV2 reports ~1 % of slant range
(0.1-0.3 m over a 25 m site) at 1-4 Hz, with a slowly varying bias from sound-speed and
mounting-angle errors, metre-scale multipath jumps near quay walls and short dropouts when the
acoustic path is shadowed; harbour currents are 0.1-0.3 m/s; the BlueROV2's open-loop speed
control is off by up to ~20 %.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from jaxrov import grid
from jaxrov.grid import namespace

#: Where inactive (padded) obstacles are parked: far outside any corridor, radius 0, so no
#: ray, grid cell or swept segment can reach them (distances > ray_max and any step).
PARKED_NED = (1.0e4, 1.0e4)

#: Number of uniforms each random formula consumes (its last axis). The environment may draw
#: ``N_FIX_DRAWS + N_DRIFT_DRAWS`` in one call and slice.
N_EPISODE_DRAWS = 16
N_FIX_DRAWS = 11
N_DRIFT_DRAWS = 4


def _f32(lo, hi=None):
    a = np.asarray((lo, lo if hi is None else hi), dtype=np.float32)
    a.flags.writeable = False
    return a


def _s32(v):
    a = np.asarray(v, dtype=np.float32)
    a.flags.writeable = False
    return a


def _i32(v):
    a = np.asarray(v, dtype=np.int32)
    a.flags.writeable = False
    return a


class DisturbanceParams(NamedTuple):
    """Ranges of the per-episode disturbances. Every field is a traced leaf.

    ``(lo, hi)`` fields are float32 ``(2,)`` arrays (int32 for the obstacle count); each
    episode draws its value uniformly in ``[lo, hi]`` (``lo == hi`` fixes it). Scalars are
    0-d arrays. Batched params (a sweep) carry a leading axis on every leaf.

    Layout:
      obstacle_count: (2,) int32 ``[k_min, k_max]``; K ~ U{k_min..k_max}, padded to the
        static obstacle array size (``CorridorConfig.n_obstacles`` is then ``k_pad >= k_max``).
      obstacle_radius_m: (2,) true radii range, metres (before the safety radius).
    Position fix (per decision, NED metres):
      fix_noise_std_m: (2,) range of the per-episode sigma of i.i.d. Gaussian noise per axis.
      bias_std_m: (2,) range of the per-episode stationary sigma of an AR(1) bias per axis.
      bias_tau_s: () AR(1) time constant of the bias, seconds.
      outlier_prob: (2,) range of the per-episode probability that a fix is a multipath jump.
      outlier_jump_m: (2,) range of the jump magnitude, metres (direction uniform).
      dropout_prob: (2,) range of the per-episode probability that a dropout starts at a fix.
      dropout_max_steps: () int32 N: a dropout lasts U{1..N} decisions, the last fix reused.
      fix_latency_s: (2,) range of the per-episode age of a fix when it arrives, seconds
        (acoustic travel and the USBL's processing): the fix describes the pose that long
        before. Up to one decision period (a longer age is clipped to it, see
        :func:`fix_from_draws`); the fix's time stamp says its age, so the estimator knows it.
    Heading:
      heading_fix_noise_std_rad: (2,) range of the sigma of the reported heading's noise.
      heading_exec_noise_std_rad: (2,) range of the sigma of the executed turn's error (today's
        ``CorridorConfig.heading_noise_std_rad``).
    Motion:
      current_speed_mps: (2,) range of the per-episode mean current speed (direction uniform).
      current_wander_std_mps: () stationary sigma per axis of the AR(1) variation around it.
      current_tau_s: () its time constant, seconds.
      speed_factor: (2,) range of the per-episode ratio travelled / commanded step.
    Calm episodes:
      calm_prob: () probability that an episode is calm: still water and an exact fix (every
        fix error, heading error, the current and the speed mismatch off; the obstacle count
        and radii are drawn as in any episode). 0 (the default): every episode draws all of
        the ranges above. See :func:`training_params` for why training mixes them in.
    """

    obstacle_count: np.ndarray = _i32((10, 10))
    obstacle_radius_m: np.ndarray = _f32(0.75, 2.0)
    fix_noise_std_m: np.ndarray = _f32(0.0)
    bias_std_m: np.ndarray = _f32(0.0)
    bias_tau_s: np.ndarray = _s32(60.0)
    outlier_prob: np.ndarray = _f32(0.0)
    outlier_jump_m: np.ndarray = _f32(0.0)
    dropout_prob: np.ndarray = _f32(0.0)
    dropout_max_steps: np.ndarray = _i32(0)
    fix_latency_s: np.ndarray = _f32(0.0)
    heading_fix_noise_std_rad: np.ndarray = _f32(0.0)
    heading_exec_noise_std_rad: np.ndarray = _f32(0.0)
    current_speed_mps: np.ndarray = _f32(0.0)
    current_wander_std_mps: np.ndarray = _s32(0.0)
    current_tau_s: np.ndarray = _s32(120.0)
    speed_factor: np.ndarray = _f32(1.0)
    calm_prob: np.ndarray = _s32(0.0)


SCALAR_FIELDS = (
    "bias_tau_s",
    "dropout_max_steps",
    "current_wander_std_mps",
    "current_tau_s",
    "calm_prob",
)
RANGE_FIELDS = tuple(f for f in DisturbanceParams._fields if f not in SCALAR_FIELDS)
INT_FIELDS = ("obstacle_count", "dropout_max_steps")

#: Sweep names that keep the meaning of today's ``CorridorConfig`` knobs:
#: name -> (field, how a value v maps to the range).
SWEEP_ALIASES = {
    "position_noise_std_m": ("fix_noise_std_m", "exact"),  # sigma exactly v, i.i.d. per fix
    "heading_noise_std_rad": ("heading_exec_noise_std_rad", "exact"),
    "current_max_mps": ("current_speed_mps", "up_to"),  # speed ~ U(0, v), as today
    "n_obstacles": ("obstacle_count", "exact"),
    "obstacles": ("obstacle_count", "exact"),
}


def _normalise(name: str, value):
    if name not in DisturbanceParams._fields:
        raise ValueError(
            f"unknown disturbance parameter {name!r}; known: {list(DisturbanceParams._fields)}"
        )
    dtype = np.int32 if name in INT_FIELDS else np.float32
    if namespace(value) is not np:  # traced or a JAX array: keep it (inside a program)
        return value.astype(dtype)
    a = np.asarray(value, dtype=np.float64)
    if name in RANGE_FIELDS:
        if a.ndim == 0:
            a = np.stack([a, a])
        if a.shape[-1] != 2:
            raise ValueError(f"{name} is a range: give (lo, hi) or one value, got {value!r}")
    elif a.ndim != 0:
        raise ValueError(f"{name} is a scalar, got shape {a.shape}: {value!r}")
    if name in INT_FIELDS and not np.all(a == np.round(a)):
        raise ValueError(f"{name} must be whole numbers, got {value!r}")
    out = a.astype(dtype)
    out.flags.writeable = False
    return out


def validate(params: DisturbanceParams) -> DisturbanceParams:
    """Check concrete (NumPy) params at the boundary; returns them. Traced params pass."""
    if any(namespace(v) is not np for v in params):
        return params
    errors = []

    def need(ok, msg):
        if not bool(np.all(ok)):
            errors.append(msg)

    for name in RANGE_FIELDS:
        r = np.asarray(getattr(params, name))
        need(np.all(np.isfinite(r)), f"{name} must be finite, got {r.tolist()}")
        need(r[..., 0] <= r[..., 1], f"{name} must satisfy lo <= hi, got {r.tolist()}")
        need(r[..., 0] >= 0, f"{name} must be >= 0, got {r.tolist()}")
    for name in SCALAR_FIELDS:
        v = np.asarray(getattr(params, name))
        need(np.isfinite(v) & (v >= 0), f"{name} must be finite and >= 0, got {v.tolist()}")
    for name in ("outlier_prob", "dropout_prob", "calm_prob"):
        r = np.asarray(getattr(params, name))
        need(r <= 1.0, f"{name} is a probability: must lie in [0, 1], got {r.tolist()}")
    need(
        np.asarray(params.obstacle_radius_m)[..., 0] > 0,
        f"obstacle_radius_m must be > 0, got {np.asarray(params.obstacle_radius_m).tolist()}",
    )
    need(
        np.asarray(params.speed_factor)[..., 0] > 0,
        f"speed_factor must be > 0, got {np.asarray(params.speed_factor).tolist()}",
    )
    if errors:
        raise ValueError("invalid DisturbanceParams: " + "; ".join(errors))
    return params


def make_params(**fields) -> DisturbanceParams:
    """``DisturbanceParams`` with the given fields (a range takes ``(lo, hi)`` or one value),
    every leaf normalised to float32 / int32, validated. No arguments: the noiseless world."""
    return replace(DisturbanceParams(), **fields)


def replace(params: DisturbanceParams, **fields) -> DisturbanceParams:
    """``params`` with some fields changed (normalised and validated like :func:`make_params`)."""
    return validate(params._replace(**{k: _normalise(k, v) for k, v in fields.items()}))


def as_dict(params: DisturbanceParams) -> dict:
    """Plain ``{field: list or number}`` (for JSON, comparisons, policy metadata)."""
    return {k: np.asarray(v).tolist() for k, v in params._asdict().items()}


def from_config(config) -> DisturbanceParams:
    """The disturbances today's :class:`jaxrov.task.CorridorConfig` knobs describe: its
    obstacle count and radii, ``position_noise_std_m`` (i.i.d. per fix), ``heading_noise_std_rad``
    (on each executed turn) and ``current_max_mps`` (speed ~ U(0, max), direction uniform)."""
    return make_params(
        obstacle_count=config.n_obstacles,
        obstacle_radius_m=config.obstacle_radius_range_m,
        fix_noise_std_m=config.position_noise_std_m,
        heading_exec_noise_std_rad=config.heading_noise_std_rad,
        current_speed_mps=(0.0, config.current_max_mps),
    )


def robust_params() -> DisturbanceParams:
    """The ``robust`` preset's training distribution (proposal), and why each range:

    * obstacle_count 5-20, radii 0.75-2 m: the issue's density range around the paper's 10
      (20 of them, inflated, still cover under 40 % of the 25 x 20 m site).
    * fix_noise_std_m 0-1.0 m: a Water Linked-class USBL gives ~1 % of slant range, 0.1-0.3 m
      over this site; the top of the range covers a degraded fix (thermocline, bubbles,
      poor calibration) and the evaluation's 1.0 m stress point, so it is trained, not
      extrapolated. One fix per 2 s decision (the USBL updates at 1-4 Hz).
    * bias_std_m 0-0.3 m, tau 60 s: sound-speed and transducer mounting-angle errors shift
      the fix slowly, by a fraction of the noise, over a dive leg.
    * outlier_prob 0-5 %, jumps 1-5 m: multipath off quay walls and hulls, the acoustic
      path bouncing once: a fix metres off, not a small wobble.
    * dropout_prob 0-10 %, up to 3 decisions (6 s): the acoustic path shadowed by an
      obstacle or the vehicle's own frame; the topside keeps reporting the last fix.
    * fix_latency_s 0.5-2 s: a USBL fix is 0.5-2 s old when it arrives (the acoustic round
      trip over 10-30 m, the transponder's turnaround and the topside's processing).
    * heading_fix_noise_std_rad 0-3 deg: the BlueROV2 compass near steel structures.
    * heading_exec_noise_std_rad 0-5 deg: ArduSub's yaw hold settles within a few degrees in
      the 2 s of a decision.
    * current_speed_mps 0-0.3 m/s (wander 0.05 m/s, tau 120 s): harbour tidal and wind-driven
      currents are 0.1-0.3 m/s; they veer slowly with gusts and harbour seiche.
    * speed_factor 0.8-1.2: the BlueROV2 is speed-controlled open loop (no DVL here), so the
      distance run in 2 s is off by up to ~20 % with battery voltage and trim.
    """
    return make_params(
        obstacle_count=(5, 20),
        obstacle_radius_m=(0.75, 2.0),
        fix_noise_std_m=(0.0, 1.0),
        bias_std_m=(0.0, 0.3),
        bias_tau_s=60.0,
        outlier_prob=(0.0, 0.05),
        outlier_jump_m=(1.0, 5.0),
        dropout_prob=(0.0, 0.10),
        dropout_max_steps=3,
        fix_latency_s=(0.5, 2.0),
        heading_fix_noise_std_rad=(0.0, math.radians(3.0)),
        heading_exec_noise_std_rad=(0.0, math.radians(5.0)),
        current_speed_mps=(0.0, 0.3),
        current_wander_std_mps=0.05,
        current_tau_s=120.0,
        speed_factor=(0.8, 1.2),
    )


#: Share of calm episodes in the robust preset's training distribution (:func:`training_params`).
TRAINING_CALM_PROB = 0.3
#: Obstacle counts the robust preset trains over (:func:`training_params`), wider and denser
#: than the rough harbour's 5-20 of :func:`robust_params`.
TRAINING_OBSTACLE_COUNT = (8, 24)


def training_params() -> DisturbanceParams:
    """What ``python -m jaxrov.ppo --preset robust`` trains over: :func:`robust_params`, with
    :data:`TRAINING_CALM_PROB` of the episodes calm (``calm_prob``: still water, an exact
    fix; obstacle count and radii as in every episode).

    Why: trained only over the rough ranges, the policy loses the precise flying that dense
    clutter needs even when the conditions are calm (20 obstacles, calm, 1 000 layouts:
    60.6 % against 82.0 % for a policy trained calm), and the evaluation's nominal world is
    such a calm day (a harbour has them, and a well-calibrated USBL at short range comes
    close). With 30 % of the episodes calm the same 20 M steps gave 70.6 % there and 98.7 %
    nominal (98.0 % without), the rough conditions within their intervals; 50 % calm gave
    more in clutter (73.7 %) and lost more under noise (docs/robustness.md).

    And :data:`TRAINING_OBSTACLE_COUNT`, 8-24 obstacles rather than 5-20: trained up to 20,
    the policy met the evaluation's densest layouts only at the edge of its range (one
    episode in eight at 19 or 20); trained up to 24, 20 obstacles lie inside it, and the floor
    of 8 keeps the sparse layouts, which the policy flies anyway, from taking the episodes.
    Measured over the 24-condition sweep (docs/robustness.md): 94.7 % of the solvable
    20-obstacle layouts against 92.5 %, 89.1 % at sigma 1.0 m against 87.9 %, the rest within
    the intervals (86.8 -> 88.6 % and 85.2 -> 87.3 % without the clearance costmap), for
    ~5 % more training time (24 obstacle slots, not 20).

    :func:`robust_params` itself stays the rough harbour (``calm_prob`` 0, 5-20 obstacles),
    which the simulated vehicle's ``--sim-harbour rough`` flies."""
    return replace(
        robust_params(),
        calm_prob=TRAINING_CALM_PROB,
        obstacle_count=_i32(TRAINING_OBSTACLE_COUNT),
    )


#: The named harbours (issue 32): the evaluation's conditions ``--harbour NAME`` and
#: ``--sweep harbour=calm,typical,rough``. Each sets every disturbance but the obstacles (the
#: others stay calm); fixed values are the harbour's, ``(lo, hi)`` a per-episode range.
#:
#: ============================  ==========================  ==========================
#: field                         typical                     rough
#: ============================  ==========================  ==========================
#: fix noise sigma               0.25 m                      0.5 m
#: fix bias sigma (tau 60 s)     0.15 m                      0.3 m
#: outliers                      2 %, 3 m jumps              5 %, 3 m jumps
#: dropouts                      5 %, up to 3 decisions      10 %, up to 3 decisions
#: compass noise                 1.5 deg                     3 deg
#: turn error                    2.5 deg                     5 deg
#: current                       U(0, 0.15) m/s, wander      U(0, 0.2) m/s, wander
#:                               0.025 m/s (tau 120 s)       0.05 m/s (tau 120 s)
#: speed factor                  0.9                         0.8
#: fix latency                   1 s                         2 s
#: ============================  ==========================  ==========================
#:
#: Why these values: a Water Linked-class USBL at this site's 10-30 m slant range gives
#: 0.1-0.3 m (typical 0.25 m) and up to 0.5 m degraded (rough); the rest is the rough half of
#: :func:`robust_params`' ranges at their middle (typical) and top (rough), as fixed values so a
#: condition is one harbour, not a distribution. The fix latency is the USBL's at short range
#: (1 s) and at its slowest update with processing (2 s, one whole decision period).
HARBOURS: dict[str, dict] = {
    "calm": {},
    "typical": dict(
        fix_noise_std_m=0.25,
        bias_std_m=0.15,
        bias_tau_s=60.0,
        outlier_prob=0.02,
        outlier_jump_m=3.0,
        dropout_prob=0.05,
        dropout_max_steps=3,
        fix_latency_s=1.0,
        heading_fix_noise_std_rad=math.radians(1.5),
        heading_exec_noise_std_rad=math.radians(2.5),
        current_speed_mps=(0.0, 0.15),
        current_wander_std_mps=0.025,
        current_tau_s=120.0,
        speed_factor=0.9,
    ),
    "rough": dict(
        fix_noise_std_m=0.5,
        bias_std_m=0.3,
        bias_tau_s=60.0,
        outlier_prob=0.05,
        outlier_jump_m=3.0,
        dropout_prob=0.10,
        dropout_max_steps=3,
        fix_latency_s=2.0,
        heading_fix_noise_std_rad=math.radians(3.0),
        heading_exec_noise_std_rad=math.radians(5.0),
        current_speed_mps=(0.0, 0.2),
        current_wander_std_mps=0.05,
        current_tau_s=120.0,
        speed_factor=0.8,
    ),
}
#: The fix latency each harbour names, seconds (its ``fix_latency_s``).
HARBOUR_LATENCY_S = {k: float(v.get("fix_latency_s", 0.0)) for k, v in HARBOURS.items()}


def harbour(name: str, params: DisturbanceParams | None = None) -> DisturbanceParams:
    """``params`` (default: the noiseless world) in harbour ``name`` (:data:`HARBOURS`): every
    disturbance the harbour's, the obstacle count and radii kept."""
    if name not in HARBOURS:
        raise ValueError(f"unknown harbour {name!r}; known: {', '.join(HARBOURS)}")
    params = DisturbanceParams() if params is None else params
    calm = DisturbanceParams()._replace(
        obstacle_count=params.obstacle_count, obstacle_radius_m=params.obstacle_radius_m
    )
    return replace(calm, **HARBOURS[name])


def sweep_value(params: DisturbanceParams, name: str, value: float) -> DisturbanceParams:
    """``params`` with the condition ``name=value`` of an evaluation sweep.

    ``name`` is a field (a range is set to exactly ``(value, value)``, a scalar to ``value``)
    or one of :data:`SWEEP_ALIASES`, today's ``CorridorConfig`` knob names with their meaning
    (``current_max_mps=v``: speed ~ U(0, v))."""
    field, how = SWEEP_ALIASES.get(name, (name, "exact"))
    if field not in DisturbanceParams._fields:
        raise ValueError(
            f"--sweep {name}: unknown disturbance parameter; known: "
            f"{sorted(DisturbanceParams._fields) + sorted(SWEEP_ALIASES)}"
        )
    return replace(params, **{field: (0.0, value) if how == "up_to" else value})


def stack(params_list) -> DisturbanceParams:
    """Stack params (NumPy) along a new leading axis: one program runs a whole sweep."""
    return DisturbanceParams(*(np.stack(leaves) for leaves in zip(*params_list, strict=True)))


# ---- padded obstacles -------------------------------------------------------------------
def obstacle_mask(n_obstacles, k_pad: int):
    """``(..., k_pad)`` bool, True for the first ``n_obstacles`` slots (static ``k_pad``)."""
    xp = namespace(n_obstacles)
    return xp.arange(k_pad) < xp.asarray(n_obstacles)[..., None]


def mask_obstacles(obstacles_ned, radii_m, mask):
    """Park inactive obstacles at :data:`PARKED_NED` with radius 0, so the unchanged rules of
    :mod:`jaxrov.task` (observation, collision) never see them. ``obstacles_ned`` ``(..., N, 2)``,
    ``radii_m`` ``(..., N)``, ``mask`` ``(..., N)`` bool. Returns ``(obstacles, radii)``."""
    xp = namespace(obstacles_ned, radii_m, mask)
    park = xp.asarray(np.asarray(PARKED_NED, np.float32))
    return (
        xp.where(mask[..., None], obstacles_ned, park).astype(obstacles_ned.dtype),
        xp.where(mask, radii_m, 0.0).astype(radii_m.dtype),
    )


def known_obstacles(obstacles_ned, radii_m, sensed=None):
    """The obstacles a planner may use: all of them (the known map), or with ``sensed``
    ``(..., N)`` bool (the map-free track's memory of what the grid has seen) only those,
    the others parked as :func:`mask_obstacles` parks padding."""
    if sensed is None:
        return obstacles_ned, radii_m
    return mask_obstacles(obstacles_ned, radii_m, sensed)


def scale_uniform(u, lo, hi):
    """``u`` in [0, 1) -> [lo, hi), exactly as ``jax.random.uniform(key, minval=lo, maxval=hi)``
    does (so the layout sampler can take traced radius ranges and keep today's draws)."""
    xp = namespace(u, lo, hi)
    return xp.maximum(lo, u * (hi - lo) + lo)


# ---- draws ------------------------------------------------------------------------------
def uniforms(key_or_rng, n: int, shape=()):
    """``shape + (n,)`` float32 uniforms in [0, 1) from a JAX key or a ``np.random.Generator``.

    On JAX: two words of ``jax.random.bits`` seed :func:`expand_words`, and each 32-bit word
    gives two 16-bit uniforms (``k / 2**16``): threefry is the dearest part of a disturbed
    env-step on CPU, and this draws one threefry block pair instead of one per word. The
    cost: probabilities resolve to 2**-16 and Box-Muller normals are cut at 4.7 sigma (a 3e-6
    tail), both far below anything a harbour test can tell apart. NumPy draws full float32."""
    if isinstance(key_or_rng, np.random.Generator):
        return key_or_rng.random(tuple(shape) + (n,), dtype=np.float32)
    import jax
    import jax.numpy as jnp

    seed = jax.random.bits(key_or_rng, tuple(shape) + (2,), jnp.uint32)
    return uniforms_from_bits(expand_words(seed, (n + 1) // 2))[..., :n]


#: The Weyl increment of :func:`expand_words` (2**32 / golden ratio, odd).
_WEYL = 0x9E3779B9


def _fmix32(h):
    """MurmurHash3's 32-bit finaliser: a bijection of uint32 with full avalanche."""
    xp = namespace(h)
    h = h ^ (h >> 16)
    h = h * xp.asarray(0x85EBCA6B, dtype=np.uint32)
    h = h ^ (h >> 13)
    h = h * xp.asarray(0xC2B2AE35, dtype=np.uint32)
    return h ^ (h >> 16)


def expand_words(seed, n: int):
    """``(..., 2)`` uint32 seed words -> ``(..., n)`` uint32 words
    ``fmix32(s0 ^ fmix32(s1 + i * 0x9E3779B9))``, ``i = 1..n`` (MurmurHash3's finaliser over
    a Weyl sequence, the construction of SplitMix-style generators).

    Why: JAX's partitionable threefry spends one 20-round block per output word, so the 8
    words of a disturbed env-step cost 8 blocks (measured: most of the randomised world's
    overhead on CPU); a seed pair costs one, the expansion ~10 integer ops a word. The words
    are a hash of 64 random bits, not independent threefry draws: ample for simulated sensor
    noise (tests/test_disturbance.py checks moments and correlations), not for cryptography.
    Written for NumPy and JAX (uint32 arithmetic wraps in both)."""
    xp = namespace(seed)
    seed = xp.asarray(seed, dtype=np.uint32)
    i = xp.arange(1, n + 1, dtype=np.uint32) * xp.asarray(_WEYL, dtype=np.uint32)
    with np.errstate(over="ignore"):
        inner = _fmix32(seed[..., 1, None] + i)
        return _fmix32(seed[..., 0, None] ^ inner)


def uniforms_from_bits(words):
    """``(..., m)`` uint32 words -> ``(..., 2m)`` float32 uniforms ``k / 2**16`` in [0, 1).

    Lets an env-step draw *one* ``jax.random.bits`` for everything (say word 0 for the
    reset-pool index, the rest for the disturbances) instead of splitting its key again:
    under vmap on CPU a split costs more than the 8 words the disturbances need."""
    xp = namespace(words)
    halves = xp.stack([words >> 16, words & 0xFFFF], axis=-1)  # interleaved: fuses better
    halves = xp.reshape(halves, words.shape[:-1] + (2 * words.shape[-1],))
    return halves.astype(np.float32) * np.float32(1.0 / 65536.0)


def _normal_pair(u0, u1):
    """Box-Muller: two independent standard normals from two uniforms in [0, 1)."""
    xp = namespace(u0, u1)
    r = xp.sqrt(-2.0 * xp.log(1.0 - u0))  # 1 - u in (0, 1]: finite
    a = (2.0 * np.pi) * u1
    return r * xp.cos(a), r * xp.sin(a)


def _ar1_phi(dt_s, tau_s):
    """AR(1) coefficient exp(-dt / tau) (tau 0: white; the guard avoids a 1/0)."""
    xp = namespace(tau_s)
    return xp.exp(-dt_s / xp.maximum(tau_s, 1e-6))


class EpisodeDisturbance(NamedTuple):
    """One episode's drawn conditions (leading batch axes allowed on every field).

    n_obstacles () int32; fix_noise_std_m, bias_std_m, bias_phi (AR(1) coefficient per
    decision), outlier_prob, outlier_jump_lo_m, outlier_jump_hi_m, dropout_prob () float32;
    dropout_max_steps () int32; fix_latency_s () the age of each fix, seconds, and
    fix_lag_frac () that age over the decision period, clipped to [0, 1];
    heading_fix_noise_std_rad, heading_exec_noise_std_rad ();
    current_mean_ned_mps (2,), current_wander_std_mps (), current_phi (); speed_factor ();
    bias0_ned (2,) and current0_ned_mps (2,): the initial AR(1) states (stationary draws).
    """

    n_obstacles: np.ndarray
    fix_noise_std_m: np.ndarray
    bias_std_m: np.ndarray
    bias_phi: np.ndarray
    outlier_prob: np.ndarray
    outlier_jump_lo_m: np.ndarray
    outlier_jump_hi_m: np.ndarray
    dropout_prob: np.ndarray
    dropout_max_steps: np.ndarray
    fix_latency_s: np.ndarray
    fix_lag_frac: np.ndarray
    heading_fix_noise_std_rad: np.ndarray
    heading_exec_noise_std_rad: np.ndarray
    current_mean_ned_mps: np.ndarray
    current_wander_std_mps: np.ndarray
    current_phi: np.ndarray
    speed_factor: np.ndarray
    bias0_ned: np.ndarray
    current0_ned_mps: np.ndarray


def episode_from_draws(u, params: DisturbanceParams, dt_s: float) -> EpisodeDisturbance:
    """The formula of :func:`sample_episode`; ``u`` ``(..., N_EPISODE_DRAWS)`` uniforms,
    ``dt_s`` the decision period (seconds)."""
    xp = namespace(u, *params)
    p = params

    def pick(r, i):  # U(lo, hi) from uniform i
        r = xp.asarray(r)
        return r[..., 0] + u[..., i] * (r[..., 1] - r[..., 0])

    k = xp.asarray(p.obstacle_count)
    n_obs = xp.minimum(k[..., 0] + xp.floor(u[..., 0] * (k[..., 1] - k[..., 0] + 1)), k[..., 1])
    bias_std = pick(p.bias_std_m, 2)
    b0n, b0e = _normal_pair(u[..., 10], u[..., 11])
    speed = pick(p.current_speed_mps, 7)
    direction = (2.0 * np.pi) * u[..., 8] - np.pi
    mean = speed[..., None] * grid.unit_vectors(direction)
    wander = xp.asarray(p.current_wander_std_mps)
    c0n, c0e = _normal_pair(u[..., 12], u[..., 13])
    # A calm episode (probability calm_prob, uniform 14) zeroes every error and the current
    # and runs at the commanded speed; a select, not a product, so calm_prob = 0 leaves the
    # draws above bit for bit.
    rough = u[..., 14] >= xp.asarray(p.calm_prob)
    f32 = lambda x: xp.asarray(x, dtype=np.float32)  # noqa: E731

    def off(x, calm=0.0):  # x, or ``calm`` in a calm episode
        x = xp.asarray(x)
        return f32(xp.where(xp.reshape(rough, rough.shape + (1,) * (x.ndim - rough.ndim)), x, calm))

    jump = xp.asarray(p.outlier_jump_m)
    latency = off(pick(p.fix_latency_s, 15))
    return EpisodeDisturbance(
        n_obstacles=xp.asarray(n_obs, dtype=np.int32),
        fix_noise_std_m=off(pick(p.fix_noise_std_m, 1)),
        bias_std_m=off(bias_std),
        bias_phi=f32(_ar1_phi(dt_s, xp.asarray(p.bias_tau_s)) + 0.0 * bias_std),
        outlier_prob=off(pick(p.outlier_prob, 3)),
        outlier_jump_lo_m=f32(jump[..., 0] + 0.0 * u[..., 3]),
        outlier_jump_hi_m=f32(jump[..., 1] + 0.0 * u[..., 3]),
        dropout_prob=off(pick(p.dropout_prob, 4)),
        dropout_max_steps=xp.asarray(xp.asarray(p.dropout_max_steps) + 0 * n_obs, np.int32),
        fix_latency_s=latency,
        fix_lag_frac=f32(xp.clip(latency / dt_s, 0.0, 1.0)),
        heading_fix_noise_std_rad=off(pick(p.heading_fix_noise_std_rad, 5)),
        heading_exec_noise_std_rad=off(pick(p.heading_exec_noise_std_rad, 6)),
        current_mean_ned_mps=off(mean),
        current_wander_std_mps=off(wander + 0.0 * speed),
        current_phi=f32(_ar1_phi(dt_s, xp.asarray(p.current_tau_s)) + 0.0 * speed),
        speed_factor=off(pick(p.speed_factor, 9), 1.0),
        bias0_ned=off(bias_std[..., None] * xp.stack([b0n, b0e], axis=-1)),
        current0_ned_mps=off(mean + wander[..., None] * xp.stack([c0n, c0e], axis=-1)),
    )


#: Uniforms an episode drew before the fix latency existed (its uniform is the last one).
_PRE_LATENCY_EPISODE_DRAWS = 15


def sample_episode(key_or_rng, params: DisturbanceParams, dt_s: float, shape=()):
    """Draw one episode's conditions (``shape`` episodes) from a JAX key or a NumPy Generator.

    The latency's uniform (the last) costs a JAX key nothing (its words come in pairs, the
    16th was drawn and unused), but a NumPy Generator's stream would shift by it: every later
    draw, so every seeded simulated vehicle (``--sim-seed``, the tests' harbours), would
    change. So a Generator draws it from a child (``Generator.spawn``, which leaves the
    parent's stream as it was) and a seed's episodes and fixes stay those they always were."""
    if not isinstance(key_or_rng, np.random.Generator):
        return episode_from_draws(uniforms(key_or_rng, N_EPISODE_DRAWS, shape), params, dt_s)
    first = uniforms(key_or_rng, _PRE_LATENCY_EPISODE_DRAWS, shape)
    rest = uniforms(key_or_rng.spawn(1)[0], N_EPISODE_DRAWS - _PRE_LATENCY_EPISODE_DRAWS, shape)
    return episode_from_draws(np.concatenate([first, rest], axis=-1), params, dt_s)


# ---- the position fix -------------------------------------------------------------------
class FixState(NamedTuple):
    """What the positioning system carries between decisions.

    bias_ned (2,) metres (the AR(1) bias); last_fix_ned (2,) (what a dropout reuses);
    dropout_left () int32 decisions still to drop; last_valid () bool, whether the last fix was
    fresh: a dropout starts only after a fresh fix (none before the first fix: there is
    nothing to reuse; none straight after one: so a stale run never exceeds N)."""

    bias_ned: np.ndarray
    last_fix_ned: np.ndarray
    dropout_left: np.ndarray
    last_valid: np.ndarray


def init_fix_state(episode: EpisodeDisturbance) -> FixState:
    """The fix state at the start of an episode (its stationary initial bias)."""
    xp = namespace(*episode)
    b = xp.asarray(episode.bias0_ned, dtype=np.float32)
    zero = xp.zeros(b.shape[:-1], np.float32)
    return FixState(b, xp.zeros_like(b), xp.zeros(b.shape[:-1], np.int32), zero > 0)


def fix_from_draws(
    u,
    episode: EpisodeDisturbance,
    state: FixState,
    true_pos_ned,
    true_heading_rad,
    prev_true_pos_ned=None,
):
    """The formula of :func:`step_fix`; ``u`` ``(..., N_FIX_DRAWS)`` uniforms.

    Latency: the fix measures the true pose ``fix_latency_s`` before now. Over a decision the
    vehicle runs a straight line from ``prev_true_pos_ned`` (the pose one decision period ago)
    to ``true_pos_ned``, so that pose is ``truth + fix_lag_frac (prev - truth)``; an age over
    one decision period is clipped to it (the harbours' 2 s is one period). Without
    ``prev_true_pos_ned`` (the episode's first fix: the vehicle waited at the start) the
    measured pose is the truth. The heading is the compass's, now (no latency).

    fix = measured pose + bias + sigma * N(0, I) + (multipath jump, with probability outlier_prob);
    the bias follows ``b' = phi b + sqrt(1 - phi^2) sigma_b N(0, I)`` (one step per decision,
    during dropouts too). A dropout starts with probability ``dropout_prob`` at a fix that is
    not already dropped, lasts U{1..N} decisions, and reports the last fix with
    ``valid = False`` (``valid`` is about the position: the heading comes from the vehicle's
    own compass over the tether, not from the acoustic link, so it never drops out). The
    heading is truth + sigma_h N(0, 1), wrapped (left untouched when the noise is exactly
    zero, so the defaults report the truth bit for bit).
    """
    xp = namespace(u, *episode, *state, true_pos_ned, true_heading_rad)
    e = episode
    n0, n1 = _normal_pair(u[..., 0], u[..., 1])
    b0, b1 = _normal_pair(u[..., 2], u[..., 3])
    h0, _ = _normal_pair(u[..., 4], u[..., 5])
    phi = e.bias_phi[..., None]
    innov = xp.sqrt(xp.maximum(1.0 - phi * phi, 0.0)) * e.bias_std_m[..., None]
    bias = phi * state.bias_ned + innov * xp.stack([b0, b1], axis=-1)
    outlier = u[..., 6] < e.outlier_prob
    jump = scale_uniform(u[..., 8], e.outlier_jump_lo_m, e.outlier_jump_hi_m)
    jump_vec = jump[..., None] * grid.unit_vectors((2.0 * np.pi) * u[..., 7])
    noise = e.fix_noise_std_m[..., None] * xp.stack([n0, n1], axis=-1)
    measured = true_pos_ned
    if prev_true_pos_ned is not None:
        lag = e.fix_lag_frac[..., None]
        measured = xp.where(lag > 0.0, measured + lag * (prev_true_pos_ned - measured), measured)
    fresh = measured + bias + noise
    fresh = xp.where(outlier[..., None], fresh + jump_vec, fresh)
    h_noise = e.heading_fix_noise_std_rad * h0
    fresh_h = xp.where(
        h_noise != 0.0, grid.wrap_angle(true_heading_rad + h_noise), true_heading_rad
    )

    in_dropout = state.dropout_left > 0
    n_max = e.dropout_max_steps
    start = ~in_dropout & state.last_valid & (n_max >= 1) & (u[..., 9] < e.dropout_prob)
    length = xp.minimum(1 + xp.floor(u[..., 10] * n_max), n_max).astype(np.int32)
    dropped = in_dropout | start
    left = xp.where(in_dropout, state.dropout_left - 1, xp.where(start, length - 1, 0))
    fix = xp.where(dropped[..., None], state.last_fix_ned, fresh).astype(np.float32)
    new_state = FixState(bias.astype(np.float32), fix, left.astype(np.int32), ~dropped)
    return fix, fresh_h.astype(np.float32), ~dropped, new_state


def step_fix(
    key_or_rng, episode, noise_state, true_pos_ned, true_heading_rad, prev_true_pos_ned=None
):
    """What the positioning system reports now: ``(fix_pos_ned (..., 2), fix_heading_rad (...),
    fix_valid (...) bool, new_noise_state)``. See :func:`fix_from_draws`."""
    shape = np.shape(true_heading_rad)
    u = uniforms(key_or_rng, N_FIX_DRAWS, shape)
    return fix_from_draws(
        u, episode, noise_state, true_pos_ned, true_heading_rad, prev_true_pos_ned
    )


# ---- the true motion --------------------------------------------------------------------
def drift_from_draws(
    u,
    episode: EpisodeDisturbance,
    current_ned_mps,
    pos_ned,
    heading_rad,
    heading_change_rad,
    step_length_m: float,
    dt_s: float,
):
    """The formula of :func:`drift`; ``u`` ``(..., N_DRIFT_DRAWS)`` uniforms.

    ``heading' = wrap(heading + dtheta + sigma_exec N(0, 1))``;
    ``pos' = pos + (speed_factor * step) (cos heading', sin heading') + dt * current``, the
    current of this decision; then ``current' = mean + phi (current - mean) + sqrt(1 - phi^2)
    sigma_w N(0, I)``. With the defaults this is :func:`jaxrov.task.move` bit for bit.
    Returns ``(pos' (..., 2), heading' (...), current' (..., 2))``.
    """
    xp = namespace(u, *episode, current_ned_mps, pos_ned, heading_rad, heading_change_rad)
    e = episode
    w0, w1 = _normal_pair(u[..., 0], u[..., 1])
    h0, _ = _normal_pair(u[..., 2], u[..., 3])
    heading = grid.wrap_angle(heading_rad + heading_change_rad + e.heading_exec_noise_std_rad * h0)
    step = (e.speed_factor * step_length_m)[..., None] * grid.unit_vectors(heading)
    pos = pos_ned + step + dt_s * current_ned_mps
    phi = e.current_phi[..., None]
    innov = xp.sqrt(xp.maximum(1.0 - phi * phi, 0.0)) * e.current_wander_std_mps[..., None]
    mean = e.current_mean_ned_mps
    current = mean + phi * (current_ned_mps - mean) + innov * xp.stack([w0, w1], axis=-1)
    return pos.astype(np.float32), heading.astype(np.float32), current.astype(np.float32)


def drift(
    key_or_rng,
    episode,
    current_ned_mps,
    pos_ned,
    heading_rad,
    heading_change_rad,
    step_length_m: float,
    dt_s: float,
):
    """Move the vehicle truly over one decision. See :func:`drift_from_draws`."""
    u = uniforms(key_or_rng, N_DRIFT_DRAWS, np.shape(heading_rad))
    return drift_from_draws(
        u, episode, current_ned_mps, pos_ned, heading_rad, heading_change_rad, step_length_m, dt_s
    )


__all__ = [
    "DisturbanceParams",
    "EpisodeDisturbance",
    "FixState",
    "as_dict",
    "drift",
    "drift_from_draws",
    "episode_from_draws",
    "expand_words",
    "fix_from_draws",
    "from_config",
    "init_fix_state",
    "known_obstacles",
    "make_params",
    "mask_obstacles",
    "obstacle_mask",
    "replace",
    "robust_params",
    "sample_episode",
    "scale_uniform",
    "stack",
    "step_fix",
    "sweep_value",
    "training_params",
    "uniforms",
    "uniforms_from_bits",
    "validate",
]
