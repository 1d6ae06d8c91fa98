"""A small demonstration policy fitted by imitation in NumPy (not the paper's PPO policy).

NumPy only (no JAX), outside the vehicle package: the vehicle flies any ``policy.npz``;
this fits one for demos and tests.

The deployment loop flies any ``policy.npz``; to exercise it end to end before a PPO run
exists (and in the tests) we fit one here, honestly labelled: an MLP on the paper's
84-dimensional observation, trained by behaviour cloning plus a few DAgger rounds to copy
an *expert that sees the true state* (signed heading error to the gate, the occupancy grid
and the boundary rays): turn towards the gate unless the path along that heading is blocked
within a few metres. The student only sees the observation, exactly as a PPO policy would.
It is saved with :func:`jaxrov.export.save_policy` (``info.kind = "imitation-demo"``).

    python -m jaxrov.imitation --out runs/demo-imitation/policy.npz

It is good enough to cross sparse missions; it is not a substitute for the trained policy
(its success rate on the paper's 10-obstacle layouts is printed, not assumed).
"""

from __future__ import annotations

import numpy as np

from jaxrov import grid, task
from jaxrov.export import save_policy
from jaxrov.task import CorridorConfig


def random_layouts(config: CorridorConfig, rng, num: int, n_obstacles: int):
    """Simple NumPy layouts: obstacle centres uniform in the workspace's bounding box, away
    from the start and the gate. Returns ``(starts (B, 2), headings (B,), obstacles (B, N, 2),
    radii (B, N))``."""
    ws = config.workspace
    lo_r, hi_r = config.obstacle_radius_range_m
    starts = config.start_point(rng.uniform(0, 1, size=num)).astype(np.float32)
    n = config.entry_inward_normal()
    headings = (np.arctan2(n[1], n[0]) + rng.uniform(-0.5, 0.5, size=num)).astype(np.float32)
    obs = rng.uniform(ws.min(0), ws.max(0), size=(num, max(n_obstacles, 1), 2)).astype(np.float32)
    radii = rng.uniform(lo_r, hi_r, size=(num, max(n_obstacles, 1))).astype(np.float32)
    clear = (np.linalg.norm(obs - starts[:, None], axis=-1) > radii + 2.5) & (
        np.linalg.norm(obs - config.goal, axis=-1) > radii + 2.5
    )
    obs = np.where(clear[..., None], obs, 1e3)  # parked far away: never seen
    if n_obstacles == 0:
        obs[:] = 1e3
    return starts, headings, obs, radii


def expert_action(config: CorridorConfig, pos, heading, obstacles, radii) -> np.ndarray:
    """Privileged expert, batched ``(B,)``: the action whose new heading points closest to
    the gate among those whose straight path is clear of inflated obstacles for 3 m and of
    the boundary for 1.5 m (else the one with the most clearance)."""
    angles = np.asarray(config.action_angles_rad, np.float32)
    to_goal = config.goal - pos
    bearing = np.arctan2(to_goal[:, 1], to_goal[:, 0])
    new_h = heading[:, None] + angles  # (B, A)
    err = np.abs(grid.wrap_angle(bearing[:, None] - new_h))
    dirs = grid.unit_vectors(new_h)  # (B, A, 2)
    hit = grid.ray_circle_hit(pos, dirs, obstacles, radii + config.safety_radius_m)  # (B, A)
    wall = grid.ray_polygon_distance(pos, dirs, config.workspace)
    dist_goal = np.linalg.norm(to_goal, axis=-1)[:, None]
    near_gate = wall >= dist_goal - 0.5  # heading to the gate: the "wall" is the exit side
    clearance = np.minimum(hit, np.where(near_gate, np.inf, wall))
    blocked = (hit < 3.0) | ((wall < 1.5) & ~near_gate)
    cost = err + np.where(blocked, 10.0 - np.minimum(clearance, 10.0) * 0.1, 0.0)
    return np.argmin(cost, axis=-1)


class _MLP:
    def __init__(self, sizes, rng):
        self.params = []
        for i, o in zip(sizes[:-1], sizes[1:], strict=True):
            self.params.append(
                [rng.normal(0, 1 / np.sqrt(i), (i, o)).astype(np.float32), np.zeros(o, np.float32)]
            )
        self.params[-1][0] *= 0.01
        self.m = [[np.zeros_like(w), np.zeros_like(b)] for w, b in self.params]
        self.v = [[np.zeros_like(w), np.zeros_like(b)] for w, b in self.params]
        self.t = 0

    def forward(self, x):
        acts = [x]
        for i, (w, b) in enumerate(self.params):
            x = x @ w + b
            if i < len(self.params) - 1:
                x = np.tanh(x)
            acts.append(x)
        return acts

    def step(self, x, y, lr=3e-3):
        acts = self.forward(x)
        z = acts[-1] - acts[-1].max(-1, keepdims=True)
        p = np.exp(z)
        p /= p.sum(-1, keepdims=True)
        g = p
        g[np.arange(len(y)), y] -= 1.0
        g /= len(y)
        self.t += 1
        for i in reversed(range(len(self.params))):
            w, b = self.params[i]
            gw, gb = acts[i].T @ g, g.sum(0)
            if i > 0:
                g = (g @ w.T) * (1 - acts[i] ** 2)
            for j, gr in enumerate((gw, gb)):
                self.m[i][j] = 0.9 * self.m[i][j] + 0.1 * gr
                self.v[i][j] = 0.999 * self.v[i][j] + 0.001 * gr * gr
                mh = self.m[i][j] / (1 - 0.9**self.t)
                vh = self.v[i][j] / (1 - 0.999**self.t)
                self.params[i][j] -= lr * mh / (np.sqrt(vh) + 1e-8)


def _rollout_states(config, policy_fn, rng, num, n_obstacles, steps):
    """Visit states with ``policy_fn`` (obs -> actions) in the training rules."""
    pos, head, obst, radii = random_layouts(config, rng, num, n_obstacles)
    alive = np.ones(num, bool)
    states = []
    angles = np.asarray(config.action_angles_rad, np.float32)
    for _ in range(steps):
        states.append((pos[alive], head[alive], obst[alive], radii[alive]))
        o = task.observe(config, pos, head, obst, radii)
        a = policy_fn(o)
        new_pos, new_head = task.move(config, pos, head, angles[a])
        code = task.classify(config, pos, new_pos, obst, radii)
        alive &= code == task.RUNNING
        pos, head = new_pos.astype(np.float32), new_head.astype(np.float32)
        if not alive.any():
            break
    return states


def fit_imitation_policy(
    config: CorridorConfig | None = None,
    *,
    seed: int = 0,
    hidden=(64,),
    n_obstacles: int = 6,
    samples: int = 20000,
    epochs: int = 6,
    dagger_rounds: int = 2,
    batch: int = 512,
):
    """Fit the demonstration policy. Returns ``(layers, obs_mean, obs_var, stats)``."""
    config = config or CorridorConfig()
    rng = np.random.default_rng(seed)
    ws = config.workspace
    # behaviour cloning on states spread over the workspace and headings
    pos = rng.uniform(ws.min(0) + 0.3, ws.max(0) - 0.3, size=(samples, 2)).astype(np.float32)
    head = rng.uniform(-np.pi, np.pi, size=samples).astype(np.float32)
    _, _, obst, radii = random_layouts(config, rng, samples, n_obstacles)
    free = np.all(
        np.linalg.norm(obst - pos[:, None], axis=-1) > radii + config.safety_radius_m, axis=-1
    )
    X = [task.observe(config, pos[free], head[free], obst[free], radii[free])]
    Y = [expert_action(config, pos[free], head[free], obst[free], radii[free])]
    data_x, data_y = np.concatenate(X), np.concatenate(Y)
    mean = data_x.mean(0)
    var = data_x.var(0) + 1e-2
    std = np.sqrt(var + 1e-8)
    net = _MLP([config.observation_size, *hidden, config.num_actions], rng)

    def train(x, y, n_epochs):
        xn = np.clip((x - mean) / std, -10, 10).astype(np.float32)
        for _ in range(n_epochs):
            idx = rng.permutation(len(xn))
            for s in range(0, len(idx) - batch + 1, batch):
                j = idx[s : s + batch]
                net.step(xn[j], y[j])

    def act(o):
        return np.argmax(net.forward(np.clip((o - mean) / std, -10, 10).astype(np.float32))[-1], -1)

    train(data_x, data_y, epochs)
    for _ in range(dagger_rounds):  # DAgger: label the states the student visits
        for p_, h_, o_, r_ in _rollout_states(
            config, act, rng, 256, n_obstacles, config.max_steps // 2
        ):
            if len(p_):
                X.append(task.observe(config, p_, h_, o_, r_))
                Y.append(expert_action(config, p_, h_, o_, r_))
        data_x, data_y = np.concatenate(X), np.concatenate(Y)
        train(data_x, data_y, max(2, epochs // 2))
    agree = float(np.mean(act(data_x) == data_y))
    layers = [(w.copy(), b.copy()) for w, b in net.params]
    return layers, mean, var, {"train_agreement": agree, "samples": int(len(data_x))}


def evaluate(config, act, seed: int, num: int, n_obstacles: int) -> dict:
    """Outcome rates of ``act`` on ``num`` NumPy layouts (training rules)."""
    rng = np.random.default_rng(seed)
    pos, head, obst, radii = random_layouts(config, rng, num, n_obstacles)
    outcome = np.zeros(num, np.int32)
    angles = np.asarray(config.action_angles_rad, np.float32)
    for _ in range(config.max_steps):
        run = outcome == task.RUNNING
        if not run.any():
            break
        a = act(task.observe(config, pos, head, obst, radii))
        new_pos, new_head = task.move(config, pos, head, angles[a])
        code = task.classify(config, pos, new_pos, obst, radii)
        outcome = np.where(run, code, outcome)
        pos = np.where(run[:, None], new_pos, pos).astype(np.float32)
        head = np.where(run, new_head, head).astype(np.float32)
    outcome = np.where(outcome == task.RUNNING, task.TIMEOUT, outcome)
    return {name: float(np.mean(outcome == i)) for i, name in enumerate(task.OUTCOME_NAMES) if i}


def save_constant_policy(
    path, config: CorridorConfig | None = None, action: int | None = None, info: dict | None = None
) -> str:
    """A ``policy.npz`` that always picks ``action`` (default: hold heading, the zero turn):
    zero weights, one bias. For bench tests of the link and the failsafes, where the vehicle
    must go straight on whatever it sees."""
    config = config or CorridorConfig()
    angles = np.asarray(config.action_angles_rad)
    a = int(np.argmin(np.abs(angles))) if action is None else int(action)
    if not 0 <= a < config.num_actions:
        raise ValueError(f"action {a} out of range 0..{config.num_actions - 1}")
    d = config.observation_size
    b = np.zeros(config.num_actions, np.float32)
    b[a] = 5.0
    return save_policy(
        path,
        [(np.zeros((d, config.num_actions), np.float32), b)],
        np.zeros(d),
        np.ones(d),
        config,
        info={"kind": "constant", "action": a, **(info or {})},
    )


if __name__ == "__main__":  # python -m jaxrov.imitation: the command, jaxrov.cli.imitation
    import runpy

    runpy.run_module("jaxrov.cli.imitation", run_name="__main__", alter_sys=True)
