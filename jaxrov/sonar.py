"""A Blue Robotics Ping360 scanning sonar and the occupancy map the vehicle builds from it.

Written once for NumPy and JAX (like :mod:`jaxrov.grid`: each function picks its array
namespace from its inputs), so the batched environment trains on the same model, and the
same map update, that the vehicle runs in NumPy on the real device's profiles.

The device, as its firmware and Blue Robotics' ping-viewer set it up (the numbers below are
the device's documented limits):

* the head turns in gradians, 400 to a turn, one ping per step of ``step_grad`` (1 is the
  finest); over a sector narrower than a turn it sweeps back and forth;
* a ping listens for ``number_of_samples`` (200-1200) samples of ``sample_period`` ticks
  of 25 ns; the range is ``samples * period * c / 2``, and for a range the viewer takes the
  most samples whose period is at least 80 ticks (:func:`device_settings`);
* the transmit pulse lasts ``4000 * range / c`` microseconds, at least 1.25 sample periods,
  within 5..1000 us and at most 64 sample periods;
* a ping thus takes its pulse, its listening time (``2 range / c``) and the head's step and
  the profile's transfer (``ping_overhead_s``, an assumption: 10 ms, a 2 Mbaud link and a
  one-gradian-class motor step; measure it on the real head), so the pings per decision
  follow from the range (:func:`pings_per_decision`).

Each ping returns an echo-intensity profile, 0..1 (the device's 0..255): here one bin per
map cell along the beam (the vehicle pools the device's samples to the same bins with
:func:`pool_samples`). The model (:func:`profiles`): a speckle noise floor (exponential
intensity), ringing in the blanked bins next to the transducer, the first return along the
beam from an obstacle or a quay wall (the workspace sides named in ``sonar_wall_sides``;
the open sides return nothing) with a fading amplitude, shadow behind it, a missed return
with probability ``p_miss`` and a spurious one at a random range with ``p_spurious``. The
beam's 2 degrees widen each obstacle by ``range * tan(1 deg)``.

The map (:func:`update_map`): log-odds over a grid of the site (the workspace's bounding box
and a margin) at ``sonar_map_resolution_m``. Each ping, at the ESTIMATED pose, lowers the
cells its beam crossed before the first return above :data:`DETECTION_THRESHOLD` and raises
that return's cell and the next (:data:`RETURN_CELLS`), so a pose error smears the map as it
does on the vehicle. The
observation's occupancy grid and the planners read the blocked cells (:func:`blocked_cells`:
those above :data:`OCCUPIED_LOGODDS`, and the unknown ones next to them; other unknown cells
read free), the grid with the safety radius round the vehicle's path (:func:`map_grid`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import numpy as np

from jaxrov.disturbance import PARKED_NED
from jaxrov.grid import namespace

SPEED_OF_SOUND_MPS = 1500.0
GRAD_PER_TURN = 400
SAMPLE_TICK_S = 25e-9
MIN_SAMPLES, MAX_SAMPLES = 200, 1200
MIN_SAMPLE_PERIOD_TICKS = 80
MAX_SAMPLE_PERIOD_TICKS = 40000
MIN_TRANSMIT_US, MAX_TRANSMIT_US = 5, 1000
#: The head's beam, degrees (horizontal; the Ping360's is about 2).
BEAM_WIDTH_DEG = 2.0
#: Intensity (0..1) above which a profile bin is a return.
DETECTION_THRESHOLD = 0.4
#: Log-odds a free pass lowers, a return raises, the bound, and what reads occupied.
LOGODDS_FREE, LOGODDS_HIT, LOGODDS_MAX = 0.4, 0.85, 4.0
OCCUPIED_LOGODDS = 0.5
#: Cells a first return raises along its beam: its own and the next (an obstacle is solid
#: behind the face the beam met; the harbour's are 0.75 m in radius or more).
RETURN_CELLS = 2
#: The site map's margin round the workspace's bounding box, metres (a wall's echo lands on
#: the side itself).
MAP_MARGIN_M = 1.0


class DeviceSettings(NamedTuple):
    """What a Ping360 ``transducer`` message carries for a range."""

    number_of_samples: int
    sample_period_ticks: int
    transmit_duration_us: int


def device_settings(range_m: float, speed_of_sound_mps: float = SPEED_OF_SOUND_MPS):
    """The settings the viewer gives ``range_m``: the most samples (<= 1200) whose sample
    period is at least 80 ticks, and the automatic transmit duration."""
    if not (math.isfinite(range_m) and 0.5 <= range_m <= 50.0):
        raise ValueError(f"a Ping360 range must lie in [0.5, 50] m, got {range_m!r}")

    def period(n):
        return int(round(2.0 * range_m / (n * speed_of_sound_mps * SAMPLE_TICK_S)))

    n = MAX_SAMPLES
    while period(n) < MIN_SAMPLE_PERIOD_TICKS and n > MIN_SAMPLES:
        n -= 1
    p = max(period(n), MIN_SAMPLE_PERIOD_TICKS)
    p_us = p * SAMPLE_TICK_S * 1e6
    tx = max(round(4000.0 * range_m / speed_of_sound_mps), int(1.25 * p_us))
    tx = max(MIN_TRANSMIT_US, min(MAX_TRANSMIT_US, int(64 * p_us), tx))
    return DeviceSettings(n, p, tx)


def settings_range_m(settings: DeviceSettings, speed_of_sound_mps=SPEED_OF_SOUND_MPS) -> float:
    """The one-way range the settings listen to."""
    s = settings
    return s.number_of_samples * s.sample_period_ticks * SAMPLE_TICK_S * speed_of_sound_mps / 2


def ping_period_s(settings: DeviceSettings, overhead_s: float) -> float:
    """One ping's time: the pulse, the listening time and the head's step + transfer."""
    listen = settings.number_of_samples * settings.sample_period_ticks * SAMPLE_TICK_S
    return settings.transmit_duration_us * 1e-6 + listen + overhead_s


@dataclasses.dataclass(frozen=True)
class Geometry:
    """The sonar's static shape, from a :class:`jaxrov.task.CorridorConfig`'s ``sonar_*``
    fields (:attr:`CorridorConfig.sonar`): what a compiled program is specialised to."""

    range_m: float
    sector_grad: int  # 400: the full turn
    step_grad: int
    pings: int  # per decision
    bins: int  # per ping, one per map cell along the beam
    bin_m: float
    blank_bins: int  # next to the transducer: ringing, never a return
    map_origin: tuple  # (north, east) of cell (0, 0)'s corner
    map_shape: tuple  # (H, W)
    resolution_m: float
    walls: tuple  # ((a, b), ...) the quay walls' end points
    safety_radius_m: float

    @classmethod
    def make(
        cls,
        workspace,
        range_m,
        sector_deg,
        step_grad,
        overhead_s,
        resolution_m,
        wall_sides,
        decision_period_s,
        safety_radius_m,
        blank_m=0.75,
    ) -> Geometry:
        ws = np.asarray(workspace, np.float64)
        pings = pings_per_decision(range_m, overhead_s, decision_period_s)
        bins = int(math.ceil(range_m / resolution_m - 1e-9))
        lo = ws.min(0) - MAP_MARGIN_M
        hi = ws.max(0) + MAP_MARGIN_M
        shape = tuple(int(math.ceil(v / resolution_m - 1e-9)) for v in hi - lo)
        walls = tuple(
            (tuple(map(float, ws[int(s)])), tuple(map(float, ws[(int(s) + 1) % 4])))
            for s in wall_sides
        )
        sector = GRAD_PER_TURN if sector_deg >= 360 else int(round(sector_deg * 400 / 360))
        return cls(
            float(range_m),
            sector,
            int(step_grad),
            pings,
            bins,
            float(range_m) / bins,
            int(math.ceil(blank_m / (float(range_m) / bins) - 0.5)),
            (float(lo[0]), float(lo[1])),
            shape,
            float(resolution_m),
            walls,
            float(safety_radius_m),
        )

    @property
    def full_turn(self) -> bool:
        return self.sector_grad >= GRAD_PER_TURN

    @functools.cached_property
    def bin_centres_m(self) -> np.ndarray:
        c = (np.arange(self.bins, dtype=np.float32) + 0.5) * np.float32(self.bin_m)
        c.setflags(write=False)
        return c

    def empty_map(self, xp=np):
        """The map before the first ping: every cell unknown (log-odds 0)."""
        return xp.zeros(self.map_shape, np.float32)


def pings_per_decision(range_m, overhead_s, decision_period_s) -> int:
    """How many pings the head makes in one decision period at ``range_m``."""
    n = int(decision_period_s // ping_period_s(device_settings(range_m), overhead_s))
    if n < 1:
        raise ValueError(
            f"a ping at {range_m} m takes longer than the {decision_period_s} s decision period"
        )
    return n


class SonarParams(NamedTuple):
    """The world's sonar conditions (traced: a sweep varies them without recompiling).

    ``noise``: the speckle floor's mean intensity; ``gain``: a return's mean amplitude
    (faded uniformly down to half); ``p_miss``: a ping misses its return (grazing
    incidence, turbid water); ``p_spurious``: a ping shows a return where nothing is
    (a fish, bubbles, a multipath off the quay)."""

    noise: float = 0.05
    gain: float = 0.8
    p_miss: float = 0.05
    p_spurious: float = 0.03


#: The sonar in each named harbour: the water gets murkier, the quay busier.
HARBOUR_SONAR = {
    "calm": SonarParams(noise=0.04, gain=0.85, p_miss=0.02, p_spurious=0.01),
    "typical": SonarParams(noise=0.05, gain=0.8, p_miss=0.05, p_spurious=0.03),
    "rough": SonarParams(noise=0.07, gain=0.75, p_miss=0.1, p_spurious=0.06),
}

#: Uniform draws a ping needs beyond one per bin: fading, miss, spurious, its range.
DRAWS_PER_PING = 4


def draws_per_decision(geom: Geometry) -> int:
    return geom.pings * (geom.bins + DRAWS_PER_PING)


def head_angles_grad(geom: Geometry, first_ping):
    """The head's angle (gradians, relative to the bow, in ``(-200, 200]``) at pings
    ``first_ping .. first_ping + pings - 1`` since the mission began: stepping round a full
    turn from the bow, or sweeping the sector centred on the bow back and forth."""
    xp = namespace(first_ping)
    n = first_ping + xp.arange(geom.pings, dtype=np.int32)
    if geom.full_turn:
        a = (n * geom.step_grad) % GRAD_PER_TURN
    else:
        m = max(geom.sector_grad // geom.step_grad, 1)
        t = n % (2 * m)
        k = xp.where(t <= m, t, 2 * m - t)
        a = k * geom.step_grad - (m * geom.step_grad) // 2
    a = xp.where(a > GRAD_PER_TURN // 2, a - GRAD_PER_TURN, a)
    return a.astype(np.float32)


def _wall_hits(xp, px, py, ux, uy, walls):
    """``(P,)`` distance along each beam to the first quay wall (inf: none)."""
    best = xp.full(px.shape, np.inf, np.float32)
    for (ax, ay), (bx, by) in walls:
        ex, ey = bx - ax, by - ay
        den = ux * ey - uy * ex
        ok = xp.abs(den) > 1e-9
        den = xp.where(ok, den, 1.0)
        wx, wy = ax - px, ay - py
        t = (wx * ey - wy * ex) / den  # along the beam
        s = (wx * uy - wy * ux) / den  # along the wall
        hit = ok & (t > 0) & (s >= 0) & (s <= 1)
        best = xp.minimum(best, xp.where(hit, t, np.inf).astype(np.float32))
    return best


def returns_m(geom: Geometry, pos_ned, beam_rad, centres, radii):
    """``(P,)`` the range of each beam's first echo: the obstacles (``centres`` ``(N, 2)``,
    true ``radii`` ``(N,)``, 0 for a parked slot) widened by the beam, or a quay wall;
    inf where the beam meets nothing within its range. ``pos_ned`` ``(P, 2)`` the
    transducer's TRUE position at each ping, ``beam_rad`` ``(P,)`` the beam's true bearing."""
    xp = namespace(pos_ned, beam_rad, centres)
    ux, uy = xp.cos(beam_rad), xp.sin(beam_rad)
    px, py = pos_ned[:, 0], pos_ned[:, 1]
    half = math.tan(math.radians(BEAM_WIDTH_DEG / 2))
    dx = centres[None, :, 0] - px[:, None]
    dy = centres[None, :, 1] - py[:, None]
    along = dx * ux[:, None] + dy * uy[:, None]
    perp2 = dx * dx + dy * dy - along * along
    r = radii[None, :] + half * xp.maximum(along, 0.0)
    hit = (radii[None, :] > 0) & (along > 0) & (perp2 <= r * r)
    t = along - xp.sqrt(xp.maximum(r * r - perp2, 0.0))
    t_obs = xp.min(xp.where(hit, xp.maximum(t, 0.0), np.inf), axis=-1, initial=np.inf)
    t = xp.minimum(t_obs, _wall_hits(xp, px, py, ux, uy, geom.walls))
    return xp.where(t <= geom.range_m, t, np.inf).astype(np.float32)


def profiles(geom: Geometry, params: SonarParams, ranges_m, u):
    """``(P, bins)`` echo intensities in [0, 1] (quantised to the device's 1/255) of pings
    whose first echoes lie at ``ranges_m`` ``(P,)``; ``u`` ``(P, bins + DRAWS_PER_PING)``
    uniforms in [0, 1)."""
    xp = namespace(ranges_m, u, params.noise)
    b = geom.bins
    idx = xp.arange(b, dtype=np.int32)
    # the speckle floor: exponential intensity, mean params.noise
    floor = -params.noise * xp.log(xp.maximum(1.0 - u[:, :b], 1e-6))
    fade = 1.0 - 0.5 * u[:, b]
    missed = u[:, b + 1] < params.p_miss
    spurious = u[:, b + 2] < params.p_spurious
    spur_bin = (u[:, b + 3] * b).astype(np.int32)
    hit_bin = xp.where(xp.isfinite(ranges_m), ranges_m / geom.bin_m, b).astype(np.int32)
    echo = (idx[None, :] == hit_bin[:, None]) & ~missed[:, None]
    shadow = idx[None, :] > hit_bin[:, None]  # nothing comes back from behind the echo
    spur = spurious[:, None] & (idx[None, :] == spur_bin[:, None]) & ~shadow
    amp = (params.gain * fade)[:, None]
    out = xp.where(shadow, 0.5 * floor, floor) + xp.where(echo | spur, amp, 0.0)
    ring = idx < geom.blank_bins
    out = xp.where(ring[None, :], 0.9 - 0.3 * u[:, :b], out)  # ringing next to the head
    out = xp.clip(out, 0.0, 1.0)
    return (xp.round(out * 255.0) / 255.0).astype(np.float32)


def first_return_bin(geom: Geometry, profile):
    """``(P,)`` the first bin past the blanked ones at or above :data:`DETECTION_THRESHOLD`
    (``bins``: none)."""
    xp = namespace(profile)
    idx = xp.arange(geom.bins, dtype=np.int32)
    hot = (profile >= DETECTION_THRESHOLD) & (idx >= geom.blank_bins)[None, :]
    return xp.min(xp.where(hot, idx[None, :], geom.bins), axis=-1).astype(np.int32)


def pool_samples(geom: Geometry, samples, range_m):
    """Device profiles (``(..., number_of_samples)`` intensities 0..255 over ``range_m``) as
    the model's ``(..., bins)`` intensities in [0, 1]: the strongest sample in each bin
    (NumPy: the vehicle's side); bins beyond the listened range read 0, samples beyond the
    geometry's range are dropped."""
    s = np.asarray(samples)
    n = s.shape[-1]
    r = (np.arange(n, dtype=np.float64) + 0.5) * (float(range_m) / n)
    k = np.minimum((r / geom.bin_m).astype(np.int64), geom.bins)  # each sample's bin
    s = s[..., : int(np.searchsorted(k, geom.bins))]  # beyond the geometry's range: dropped
    starts = np.searchsorted(k, np.arange(geom.bins))  # the first sample of each bin
    filled = starts < np.searchsorted(k, np.arange(geom.bins), side="right")
    out = np.zeros(s.shape[:-1] + (geom.bins,), np.float32)
    if filled.any():
        peak = np.maximum.reduceat(s, starts[filled], axis=-1)
        out[..., filled] = peak.astype(np.float32) / np.float32(255.0)
    return out


def fast_atan2(y, x):
    """``atan2(y, x)`` in radians to within 2e-5 (a degree-11 odd minimax polynomial on
    [0, 1] and the octant's symmetries): multiplies, adds and one division, which XLA
    vectorises on a CPU where its own ``atan2`` does not (10 ns a cell, most of a map update
    otherwise)."""
    xp = namespace(y, x)
    ax, ay = xp.abs(x), xp.abs(y)
    hi = xp.maximum(ax, ay)
    z = xp.minimum(ax, ay) / xp.maximum(hi, np.float32(1e-30))
    z2 = z * z
    p = np.float32(-0.01172120)
    for c in (0.05265332, -0.11643287, 0.19354346, -0.33262347, 0.99997726):
        p = p * z2 + np.float32(c)
    t = p * z
    t = xp.where(ay > ax, np.float32(np.pi / 2) - t, t)
    t = xp.where(x < 0, np.float32(np.pi) - t, t)
    return xp.where(y < 0, -t, t)


def _angular_slots(geom: Geometry):
    """``(slots, offset)``: the head's angles fall in ``slots`` of ``step_grad`` gradians;
    angle ``a`` (relative, gradians) is slot ``round((a + offset) / step)``."""
    if geom.full_turn:
        return -(-GRAD_PER_TURN // geom.step_grad), 0
    m = max(geom.sector_grad // geom.step_grad, 1)
    return m + 1, (m * geom.step_grad) // 2


def _slot(geom: Geometry, xp, angle_grad):
    slots, offset = _angular_slots(geom)
    k = xp.round((angle_grad + np.float32(offset)) / np.float32(geom.step_grad)).astype(np.int32)
    return k % slots if geom.full_turn else k


@functools.lru_cache(maxsize=16)
def _cell_centres(geom: Geometry):
    h, w = geom.map_shape
    r = geom.resolution_m
    x = (np.arange(h, dtype=np.float64) + 0.5) * r + geom.map_origin[0]
    y = (np.arange(w, dtype=np.float64) + 0.5) * r + geom.map_origin[1]
    cx, cy = np.meshgrid(x.astype(np.float32), y.astype(np.float32), indexing="ij")
    cx.setflags(write=False)
    cy.setflags(write=False)
    return cx, cy


def update_map(geom: Geometry, logodds, pos_ned, heading_rad, rel_grad, det_bin):
    """``logodds`` ``(H, W)`` after one decision's pings, seen from ``pos_ned`` ``(2,)`` and
    ``heading_rad`` () (the ESTIMATED pose at the middle of the decision's move): the pings'
    head angles ``rel_grad`` ``(P,)`` (gradians from the bow) and their first returns' bins
    ``det_bin`` ``(P,)`` (:func:`first_return_bin`).

    An inverse sensor model over the whole map, one pass: each cell lies in one slot of the
    head's angular steps (the nearest beam) and one range bin; a slot pinged this decision
    (the nearest return when the sweep crossed it twice) lowers the cells before its return,
    raises the :data:`RETURN_CELLS` from the return's on and leaves those behind them, and
    the blanked ones, as they were. Dense rather than a scatter along each beam: every swept
    cell gets exactly one update, and XLA vectorises it (a scatter of ``P * bins`` updates
    was 6x dearer on CPU)."""
    xp = namespace(logodds, pos_ned, heading_rad, rel_grad)
    slots, _ = _angular_slots(geom)
    table = xp.full((slots + 1,), geom.bins + 1, np.int32)  # the last slot: off the sector
    k = _slot(geom, xp, rel_grad)
    k = xp.where((k >= 0) & (k < slots), k, slots)
    if xp is np:
        np.minimum.at(table, k, det_bin.astype(np.int32))
    else:
        table = table.at[k].min(det_bin.astype(np.int32))
    cx, cy = _cell_centres(geom)
    dx, dy = cx - pos_ned[0], cy - pos_ned[1]
    ch, sh = xp.cos(heading_rad), xp.sin(heading_rad)
    fwd, right = dx * ch + dy * sh, dy * ch - dx * sh  # the cell in the body frame
    r = xp.sqrt(dx * dx + dy * dy)
    a = fast_atan2(right, fwd) * np.float32(GRAD_PER_TURN / (2 * np.pi))
    kc = _slot(geom, xp, a)
    kc = xp.where((kc >= 0) & (kc < slots), kc, slots)
    det = table[kc]
    rb = (r / np.float32(geom.bin_m)).astype(np.int32)
    swept = (det <= geom.bins) & (rb >= geom.blank_bins) & (rb < geom.bins)
    delta = xp.where(rb < det, np.float32(-LOGODDS_FREE), np.float32(LOGODDS_HIT))
    delta = xp.where(swept & (rb <= det + RETURN_CELLS - 1), delta, np.float32(0.0))
    new = logodds + delta
    if xp is np:
        return np.clip(new, -LOGODDS_MAX, LOGODDS_MAX).astype(np.float32)
    # JAX: the clip in a loop of two trips (the second a no-op). A loop's result is a buffer
    # of its own, so XLA cannot fuse the update into the gathers that read the map next (the
    # grid, the planners' cells). Fused, each of those gathers recomputed its cell's update
    # in scalar code: 2.7x the sonar step's time (docs/sonar.md, Speed). A one-trip loop, an
    # identity body or an optimisation barrier is simplified away before fusion.
    import jax

    def clip(_, m):
        return xp.clip(m, -LOGODDS_MAX, LOGODDS_MAX)

    return jax.lax.fori_loop(0, 2, clip, new.astype(np.float32))


def occupied_cells(logodds):
    """``(H, W)`` bool: the cells whose log-odds say occupied (above :data:`OCCUPIED_LOGODDS`)."""
    return logodds > OCCUPIED_LOGODDS


def blocked_cells(logodds):
    """``(H, W)`` bool: what the grid and the planners treat as an obstacle. The occupied
    cells, and the unknown cells (never swept, log-odds exactly 0) next to one of them, the
    eight neighbours: a first return maps only the face of an obstacle that the beam met,
    and the obstacle goes on into what the sonar has not seen (its sides, its shadow).
    Known-free cells stay free; unknown cells away from any return read free. Why and what
    it changed: docs/sonar.md, The map."""
    xp = namespace(logodds)
    occ = occupied_cells(logodds)
    h, w = occ.shape
    pad = xp.pad(occ, 1)
    near = occ
    for di in range(3):
        for dj in range(3):
            if di != 1 or dj != 1:
                near = near | pad[di : di + h, dj : dj + w]
    return occ | (near & (logodds == 0))


def stamp_obstacles(geom: Geometry, logodds, centres, radii):
    """``logodds`` with known obstacles (a mission's virtual ones, ``centres`` ``(N, 2)``,
    true ``radii`` ``(N,)``) written in: every cell whose square meets a circle reads
    :data:`LOGODDS_MAX`. The vehicle stamps them into the map it reads, so a mission may
    hold virtual obstacles, sensed ones, or both, and the grid sees both."""
    xp = namespace(logodds, centres, radii)
    cx, cy = _cell_centres(geom)
    half = np.float32(0.5 * geom.resolution_m)
    dx = xp.maximum(xp.abs(cx[None] - centres[:, 0, None, None]) - half, np.float32(0.0))
    dy = xp.maximum(xp.abs(cy[None] - centres[:, 1, None, None]) - half, np.float32(0.0))
    hit = xp.any(dx * dx + dy * dy <= (radii * radii)[:, None, None], axis=0)
    return xp.where(hit, np.float32(LOGODDS_MAX), logodds).astype(np.float32)


def returns_ned(geom: Geometry, pos_ned, heading_rad, rel_grad, det_bin):
    """``(R, 2)`` NED points of the pings' first returns (the bins' centres), seen from
    ``pos_ned``, ``heading_rad`` as :func:`update_map` folds them in: what the mission log
    records and the twin draws. NumPy (the vehicle's side)."""
    det = np.asarray(det_bin)
    keep = det < geom.bins
    a = np.float32(heading_rad) + np.asarray(rel_grad, np.float32)[keep] * np.float32(
        2 * np.pi / GRAD_PER_TURN
    )
    r = (det[keep].astype(np.float32) + np.float32(0.5)) * np.float32(geom.bin_m)
    p = np.asarray(pos_ned, np.float32)
    return np.stack([p[0] + r * np.cos(a), p[1] + r * np.sin(a)], axis=-1)


def blocked_circles(geom: Geometry, logodds):
    """Every blocked cell of the map (:func:`blocked_cells`) as an obstacle, ``((M, 2)``
    centres, ``(M,)`` radii round the cells' corners): the built map in the mission's
    obstacle format, for the mission log and the twin."""
    b = np.asarray(blocked_cells(np.asarray(logodds)))
    cx, cy = _cell_centres(geom)
    return np.stack([cx[b], cy[b]], axis=-1), np.full(int(b.sum()), _cell_radius(geom), np.float32)


def _cell_radius(geom: Geometry) -> np.float32:
    """A map cell as an obstacle: the circle round its corners."""
    return np.float32(geom.resolution_m * math.sqrt(0.5))


def map_lookup(geom: Geometry, occupied, points):
    """``occupied`` read at ``points`` ``(..., 2)`` (False off the map)."""
    xp = namespace(occupied, points)
    res = geom.resolution_m
    i = xp.floor((points[..., 0] - geom.map_origin[0]) / res).astype(np.int32)
    j = xp.floor((points[..., 1] - geom.map_origin[1]) / res).astype(np.int32)
    h, w = geom.map_shape
    inside = (i >= 0) & (i < h) & (j >= 0) & (j < w)
    return occupied[xp.clip(i, 0, h - 1), xp.clip(j, 0, w - 1)] & inside


def map_grid(geom: Geometry, logodds, pos_ned, u, distances_m):
    """The occupancy grid ``(S, J, K)`` read from the built map: cell ``(s, j, k)`` is 1 when
    the vehicle, a disc of the safety radius ``r``, moving straight from ``pos_ned`` ``(2,)``
    along ``u[k]`` ``(K, 2)`` for ``distances_m[s, j]``, would cover a blocked cell: the
    map read once a cell along the path and ``r`` to either side, up to ``r`` beyond its end
    (the grid's inflation of the obstacles by the safety radius, done at the read)."""
    xp = namespace(logodds, pos_ned, u)
    step, r = geom.resolution_m, geom.safety_radius_m
    d = np.asarray(distances_m, np.float32)
    far = float(d.max()) + r
    s = np.arange(1, int(math.ceil(far / step - 1e-9)) + 1, dtype=np.float32) * np.float32(step)
    s = np.minimum(s, np.float32(far))
    side = xp.stack([u[:, 1], -u[:, 0]], axis=-1)  # (K, 2): to the right of each direction
    lat = np.asarray([-r, 0.0, r], np.float32) if r > 0 else np.zeros(1, np.float32)
    pts = (
        pos_ned
        + xp.asarray(s)[:, None, None, None] * u[None, :, None, :]
        + xp.asarray(lat)[None, None, :, None] * side[None, :, None, :]
    )  # (M, K, L, 2)
    hit = xp.any(map_lookup(geom, blocked_cells(logodds), pts), axis=-1)  # (M, K)
    n = np.searchsorted(s, d + np.float32(r + 1e-6), side="right")  # samples within each reach
    rows = [xp.any(hit[: max(int(c), 1)], axis=0) for c in n.ravel()]
    return xp.reshape(xp.stack(rows).astype(np.float32), d.shape + (u.shape[0],))


#: How many of the built map's blocked cells a planner or the shield plans around.
MAP_OBSTACLES = 48


def map_obstacles(geom: Geometry, logodds, pos_ned, n: int = MAP_OBSTACLES):
    """The built map as obstacles a planner takes (``(n, 2)`` centres, ``(n,)`` radii, the
    safety radius still to add, like the mission's): the ``n`` blocked cells nearest
    ``pos_ned`` ``(2,)`` (:func:`blocked_cells`), each a circle round its corners; the slots
    with no blocked cell within the sonar's range parked far away with radius 0 (as the
    obstacle padding is).
    What ``dwa``, ``dwa-path`` and the shield know of the obstacles on the sonar track: the
    map the policy reads."""
    xp = namespace(logodds, pos_ned)
    cx, cy = _cell_centres(geom)
    dx, dy = cx - pos_ned[0], cy - pos_ned[1]
    d2 = xp.reshape(dx * dx + dy * dy, (-1,))
    occ = xp.reshape(blocked_cells(logodds), (-1,)) & (d2 <= np.float32(geom.range_m**2))
    key = xp.where(occ, d2, np.float32(np.inf))
    if xp is np:
        idx = np.argsort(key, kind="stable")[:n]
    else:
        import jax

        idx = jax.lax.top_k(-key, n)[1]
    ok = xp.isfinite(key[idx])
    centres = xp.stack([xp.asarray(cx.reshape(-1))[idx], xp.asarray(cy.reshape(-1))[idx]], -1)
    radius = _cell_radius(geom)
    return (
        xp.where(ok[:, None], centres, xp.asarray(PARKED_NED, np.float32)).astype(np.float32),
        xp.where(ok, radius, np.float32(0.0)).astype(np.float32),
    )


def positions_along(prev, new, pings):
    """``(P, 2)`` positions at pings spread over a decision's straight move ``prev -> new``."""
    xp = namespace(prev, new)
    f = (xp.arange(pings, dtype=np.float32) + 0.5) / np.float32(pings)
    return prev[None, :] + f[:, None] * (new - prev)[None, :]


def sense(
    geom: Geometry,
    params: SonarParams,
    logodds,
    first_ping,
    true_move,
    true_heading,
    est_move,
    est_heading,
    centres,
    radii,
    u,
):
    """One decision's pings and the map they build: ``(logodds, profiles (P, bins),
    det_bin (P,))``.

    The beams leave the TRUE poses (``true_move`` = ``(prev (2,), new (2,))``, the pings
    spread along it, ``true_heading`` ()) and meet the true obstacles (``centres``,
    ``radii``); the map is updated at the ESTIMATED poses (``est_move``, ``est_heading``),
    as the vehicle updates it (from the middle of the move: :func:`update_map`).
    ``first_ping``: pings since the episode began (the head's place in its sweep); ``u``
    ``(draws_per_decision(geom),)`` uniforms."""
    xp = namespace(true_heading, est_heading, u)
    rel_grad = head_angles_grad(geom, first_ping)
    rel = rel_grad * np.float32(2 * np.pi / GRAD_PER_TURN)
    true_pos = positions_along(*true_move, geom.pings)
    r = returns_m(geom, true_pos, true_heading + rel, centres, radii)
    prof = profiles(geom, params, r, xp.reshape(u, (geom.pings, geom.bins + DRAWS_PER_PING)))
    det = first_return_bin(geom, prof)
    mid = np.float32(0.5) * (est_move[0] + est_move[1])
    return update_map(geom, logodds, mid, est_heading, rel_grad, det), prof, det
