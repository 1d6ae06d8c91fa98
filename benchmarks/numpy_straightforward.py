"""The shared NumPy simulator against a straightforward hand-written one, interleaved.

Issue 14 measures :class:`jaxrov.numpy_env.NumpyCorridorEnv` (the shared ``task.py`` /
``grid.py`` rules on NumPy ``float32``) against "a straightforward NumPy implementation of the
same work per step". This file is that implementation, written as a competent NumPy user would
write the paper's environment for one vehicle: ``float64``, one ``@`` per contraction, the
constants of the workspace precomputed, no shared kernels. It is a *baseline for timing only*:
the project's rules live in ``task.py``, and this copy is checked against them here, not used
anywhere else.

Both simulators step the same pre-sampled layouts with the same random actions, alternately
in one process (``--rounds`` each; the best round is reported). Before timing, the two are
compared on every step of the first round: observations (within 1e-4), outcomes and rewards
(within 1e-4) must agree on the steps where both are still on the same trajectory; the share
that agrees is printed (float64 against float32 rounding can flip a borderline outcome).

Usage::

    python benchmarks/numpy_straightforward.py                  # 5000 steps, 5 rounds
    python benchmarks/numpy_straightforward.py --steps 3000 --rounds 7
"""

from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np

from jaxrov.numpy_env import NumpyCorridorEnv, sample_layout
from jaxrov.task import CorridorConfig


class StraightforwardEnv:
    """The corridor task for one vehicle in plain NumPy (float64), Gymnasium-style ``step``."""

    def __init__(self, config: CorridorConfig):
        c = self.config = config
        ws = np.asarray(c.workspace_ned, np.float64)
        self.goal = ws[2:4].mean(0)
        self.gate = np.asarray(c.gate, np.float64)
        self.d_max = float(c.d_max)
        self.dirs = np.asarray(c.grid_directions_rad + c.ray_angles_rad)
        self.n_dirs = len(c.grid_directions_rad)
        self.dists = np.asarray(c.grid_distances_m)[:, None]
        self.angles = list(c.action_angles_rad)
        edges = np.roll(ws, -1, axis=0) - ws
        area = 0.5 * np.sum(ws[:, 0] * np.roll(ws[:, 1], -1) - ws[:, 1] * np.roll(ws[:, 0], -1))
        n = np.sign(area) * np.stack([edges[:, 1], -edges[:, 0]], -1)
        self.normals = n / np.linalg.norm(n, axis=-1, keepdims=True)  # outward
        self.offsets = np.sum(self.normals * ws, -1)
        self.sides = np.sign(area) * edges  # for the inside test: cross(e, p - v) >= 0
        self.corners = ws
        e_in, e_out = ws[1] - ws[0], ws[3] - ws[2]
        self.line_in = (ws[0], e_in / np.linalg.norm(e_in))
        self.line_out = (ws[2], e_out / np.linalg.norm(e_out))
        mid_out, mid_in = ws[2:4].mean(0), ws[0:2].mean(0)
        self.sign_in = np.sign(self._cross(self.line_in[1], mid_out - self.line_in[0]))
        self.sign_out = np.sign(self._cross(self.line_out[1], mid_in - self.line_out[0]))
        self.milestones = np.asarray(c.milestones)
        self.bonus = np.asarray(c.milestone_bonus)

    @staticmethod
    def _cross(a, b):
        return a[0] * b[1] - a[1] * b[0]

    def _progress(self, p):
        d_in = self.sign_in * self._cross(self.line_in[1], p - self.line_in[0])
        d_out = self.sign_out * self._cross(self.line_out[1], p - self.line_out[0])
        return min(max(d_in / max(d_in + d_out, 1e-12), 0.0), 1.0)

    def reset(self, layout: dict) -> np.ndarray:
        self.pos = np.asarray(layout["start_pos_ned"], np.float64)
        self.heading = float(layout["start_heading_rad"])
        self.centres = np.asarray(layout["obstacles_ned"], np.float64)
        self.r2 = (
            np.asarray(layout["obstacle_radii_m"], np.float64) + self.config.safety_radius_m
        ) ** 2
        self.progress = self._progress(self.pos)
        self.done_milestones = np.zeros(len(self.milestones), bool)
        self.steps = 0
        return self._observe()

    def _inside(self, p):
        side = self.sides[:, 0] * (p[1] - self.corners[:, 1])
        return bool((side - self.sides[:, 1] * (p[0] - self.corners[:, 0]) >= -1e-9).all())

    def _observe(self) -> np.ndarray:
        p, h = self.pos, self.heading
        to_goal = self.goal - p
        err = (math.atan2(to_goal[1], to_goal[0]) - h + math.pi) % (2 * math.pi) - math.pi
        ang = h + self.dirs
        u = np.empty((len(ang), 2))  # (7 + 12, 2)
        u[:, 0], u[:, 1] = np.cos(ang), np.sin(ang)
        # Occupancy: first hit of each grid ray on the inflated circles.
        w = p - self.centres  # (N, 2)
        b = u[: self.n_dirs] @ w.T  # (7, N)
        c = np.einsum("ij,ij->i", w, w) - self.r2
        disc = b * b - c
        t = -b - np.sqrt(np.maximum(disc, 0.0))
        t = np.where((disc >= 0) & (t >= 0), t, np.inf).min(axis=1)
        if (c <= 0).any():
            t[:] = 0.0
        occ = (t[None, :] <= self.dists).ravel()
        # Boundary rays: exit distance from the convex workspace.
        if self._inside(p):
            d = np.maximum(self.offsets - self.normals @ p, 0.0)
            toward = u[self.n_dirs :] @ self.normals.T  # (12, 4)
            ok = toward > 1e-12
            rays = np.where(ok, d / np.where(ok, toward, 1.0), np.inf).min(axis=1)
        else:
            rays = np.zeros(len(u) - self.n_dirs)
        cues = [math.hypot(to_goal[0], to_goal[1]) / self.d_max, abs(err) / math.pi]
        rays = np.minimum(rays / self.config.ray_max_m, 1.0)  # >= 0 by construction
        return np.concatenate([cues, occ, rays]).astype(np.float32)

    def step(self, action: int):
        c = self.config
        h = (self.heading + self.angles[action] + math.pi) % (2 * math.pi) - math.pi
        prev = self.pos
        pos = prev + c.step_length_m * np.array([math.cos(h), math.sin(h)])
        # Swept collision: the segment's closest point to each inflated circle.
        d = pos - prev
        w = self.centres - prev
        s = np.minimum(np.maximum(w @ d / max(d @ d, 1e-12), 0.0), 1.0)
        e = w - s[:, None] * d
        hit = bool(((e * e).sum(axis=1) <= self.r2).any())
        g0, g1 = self.gate
        eg = g1 - g0
        den = self._cross(d, eg)
        through = False
        if abs(den) >= 1e-12:
            ap = g0 - prev
            tt, ss = self._cross(ap, eg) / den, self._cross(ap, d) / den
            through = 0.0 <= tt <= 1.0 and 0.0 <= ss <= 1.0
        inside = self._inside(pos)
        outcome = 2 if hit else (1 if through else (0 if inside else 3))
        p_new = self._progress(pos)
        if outcome == 1:
            r = c.b_succ
        elif outcome in (2, 3):
            r = c.b_fail
        elif p_new > self.progress:
            newly = (self.progress < self.milestones) & (p_new >= self.milestones)
            newly &= ~self.done_milestones
            self.done_milestones |= newly
            r = c.b_prog * p_new + float(self.bonus[newly].sum())
        else:
            r = 0.0
        self.pos, self.heading, self.progress = pos, h, p_new
        self.steps += 1
        terminated = outcome != 0
        truncated = not terminated and self.steps >= c.max_steps
        return self._observe(), r, terminated, truncated, {"outcome": 4 if truncated else outcome}


def _run(env, layouts, actions, record=None):
    env.reset(layouts[0])
    k = 0
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        if record is not None:
            record.append((obs, r, info["outcome"], k))
        if term or trunc:
            k += 1
            env.reset(layouts[k % len(layouts)])


def compare(config, layouts, actions) -> tuple[float, int]:
    """Share of steps on which the two agree (observation, reward, outcome), counted while
    both are on the same episode; and the number of steps compared."""
    a, b = [], []
    _run(NumpyCorridorEnv(config), layouts, actions, a)
    _run(StraightforwardEnv(config), layouts, actions, b)
    agree = n = 0
    for (oa, ra, ca, ka), (ob, rb, cb, kb) in zip(a, b, strict=True):
        if ka != kb:  # the episode boundaries differ (an outcome flipped earlier)
            break
        n += 1
        agree += bool(np.allclose(oa, ob, atol=1e-4) and abs(ra - rb) < 1e-4 and ca == cb)
    return agree / max(n, 1), n


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=5000)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.steps < 1 or args.rounds < 1:
        p.error("--steps and --rounds must be positive")
    config = CorridorConfig()
    rng = np.random.default_rng(args.seed)
    layouts = [sample_layout(rng, config) for _ in range(64)]
    actions = rng.integers(0, config.num_actions, size=args.steps).tolist()
    share, n = compare(config, layouts, actions)
    print(f"agreement: {share:.2%} of {n} steps (observation, reward and outcome)")
    envs = {
        "shared (jaxrov.numpy_env)": NumpyCorridorEnv(config),
        "straightforward": StraightforwardEnv(config),
    }
    best = {k: (0.0, 0.0) for k in envs}
    for _ in range(args.rounds):
        for name, env in envs.items():
            t0, c0 = time.perf_counter(), time.process_time()
            _run(env, layouts, actions)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            w, c = best[name]
            best[name] = (max(w, args.steps / wall), max(c, args.steps / cpu))
    print(f"NumPy {np.__version__}, load average {os.getloadavg()}")
    for name, (w, c) in best.items():
        print(
            f"{name:>27}: {w:,.0f} env-steps/s wall-clock, {c:,.0f} per CPU-second "
            f"(best of {args.rounds})"
        )
    ratio = best["straightforward"][0] / best["shared (jaxrov.numpy_env)"][0]
    print(f"straightforward / shared = {ratio:.2f}x wall-clock")


if __name__ == "__main__":
    main()
