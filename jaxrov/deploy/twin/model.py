"""The twin's state: mission-log records in, a supervision picture and a prediction out.

No web stack here (NumPy, :mod:`jaxrov.task`, :mod:`jaxrov.numpy_env`), so the same code is
fed live by :class:`~jaxrov.deploy.twin.server.TwinServer` and by a replay, and is unit
tested without a browser. :class:`TwinModel` is *not* thread-safe: one thread (the server's)
feeds it.

The prediction (:func:`predict_path`): from the pose of a ``decision`` record, the same
policy (greedy, as :func:`jaxrov.deploy.loop.decide`) under the same rules
(:class:`jaxrov.numpy_env.NumpyCorridorEnv`, i.e. :mod:`jaxrov.task`; no current, no
noise) is rolled out until the episode ends (gate, collision, out of area) or
``horizon_steps`` steps. It is refreshed at every decision.

The divergence (:func:`divergence_m`): the twin moves along its predicted path at the
mission speed (``speed_mps``; one step of ``speed_mps * decision_period_s`` metres per
decision period). At mission time ``t`` after the decision made at ``t_k``, the part of the
prediction the twin has covered is the polyline from the decision's position along the
predicted path for an arc length ``speed_mps * (t - t_k)``. The divergence is the distance
from the vehicle's latest accepted fix to that covered part. It measures how far the
vehicle has departed sideways from (or run ahead of) what the twin expected since the last
decision; a vehicle that lags behind the twin (slower, holding) is not diverging. It is
evaluated at every accepted fix and at each decision (against the previous prediction,
before it is refreshed). The alarm is on while the divergence exceeds ``divergence_m``.

Records are read tolerantly: any missing field shows as ``None`` ("—" on the page), so a
log from an older or newer loop still plays. Field names looked up (first one present):
see ``_FIELDS``.

Sonar (the loop's ``sonar`` record carries these at every decision,
:meth:`jaxrov.deploy.ping360.SonarMapper.record`; the 2D and 3D views draw them when a record
of any kind carries them; :data:`SONAR_FIELDS`):

* ``sonar_returns_ned``: ``[[n, e, d], ...]`` the latest scan's returns, NED metres (each
  record replaces the last scan; at most :data:`MAX_SONAR_POINTS` are kept);
* ``map_obstacles_ned`` ``[[n, e], ...]`` and ``map_obstacle_radii_m`` ``[r, ...]``: the
  built map so far, as obstacles in the mission's format (each record replaces the map).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time

import numpy as np

from jaxrov import task

# Candidate record field names for values that newer loops may add (first match wins).
_FIELDS = {
    "telemetry_age_s": ("telemetry_age_s", "tel_age_s", "link_telemetry_age_s"),
    "heartbeat_age_s": ("heartbeat_age_s", "hb_age_s", "link_heartbeat_age_s"),
    "rejected_frames": ("bad_frames", "rejected_frames", "bad_messages"),
    "foreign_frames": ("foreign_frames",),
    "rejected_fixes": ("rejected_fixes",),
    "signature_rejects": ("signature_rejects",),
    "safety_state": ("safety_state",),
    "safety_reason": ("safety_reason",),
    "shield_mask": ("shield_mask",),
    "est_pos_ned": ("est_pos_ned", "estimate_ned", "pos_est_ned"),
    "sonar_returns_ned": ("sonar_returns_ned",),
    "map_obstacles_ned": ("map_obstacles_ned",),
    "map_obstacle_radii_m": ("map_obstacle_radii_m",),
}
#: the sonar's record fields (module docstring), drawn by the 3D view
SONAR_FIELDS = ("sonar_returns_ned", "map_obstacles_ned", "map_obstacle_radii_m")
#: sonar returns and built-map obstacles kept (the latest), at most
MAX_SONAR_POINTS = 5000


def _get(rec: dict, name: str):
    for key in _FIELDS[name]:
        if key in rec and rec[key] is not None:
            return rec[key]
    link = rec.get("link")
    if isinstance(link, dict):
        for key in _FIELDS[name]:
            if key in link and link[key] is not None:
                return link[key]
    return None


def _xy(v):
    """``[n, e]`` floats of a position field (2 or 3 long), or ``None`` if unusable."""
    try:
        a = np.asarray(v, np.float64).reshape(-1)
    except (TypeError, ValueError):
        return None
    if a.size < 2 or not np.all(np.isfinite(a[:2])):
        return None
    return [float(a[0]), float(a[1])]


def _points(v, dim: int):
    """``v`` as a list of finite ``dim``-long points (bad rows dropped), at most
    :data:`MAX_SONAR_POINTS` (the latest), or ``None`` if ``v`` is not a list."""
    if not isinstance(v, list):
        return None
    out = []
    for p in v[-MAX_SONAR_POINTS:]:
        try:
            a = [float(x) for x in p[:dim]]
        except (TypeError, ValueError):
            continue
        if len(a) == dim and all(math.isfinite(x) for x in a):
            out.append(a)
    return out


def _num(v):
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def to_json_safe(x):
    """JSON-safe copy: arrays -> lists, non-finite floats -> None."""
    if isinstance(x, dict):
        return {str(k): to_json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_json_safe(v) for v in x]
    if isinstance(x, np.ndarray):
        return to_json_safe(x.tolist())
    if isinstance(x, (float, np.floating)):
        f = float(x)
        return f if math.isfinite(f) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    return x


# ---- the prediction -----------------------------------------------------------------------
class Predictor:
    """Rolls out ``policy`` under the task rules from any pose (see the module docstring).

    ``config`` is the mission's task configuration (the ``start`` record's ``config``);
    ``obstacles_ned`` ``(N, 2)`` and ``radii_m`` ``(N,)`` the virtual obstacles (true radii).
    The :class:`~jaxrov.numpy_env.NumpyCorridorEnv` is built once and reset per prediction."""

    def __init__(self, policy, config: task.CorridorConfig, obstacles_ned, radii_m):
        from jaxrov.numpy_env import NumpyCorridorEnv

        self.policy = policy
        self.obstacles = np.asarray(obstacles_ned, np.float32).reshape(-1, 2)
        self.radii = np.asarray(radii_m, np.float32).reshape(-1)
        self.config = dataclasses.replace(config, n_obstacles=len(self.radii))
        self.env = NumpyCorridorEnv(self.config, seed=0)

    def __call__(self, pos_ned, heading_rad, horizon_steps: int) -> dict:
        env = self.env
        pos = np.asarray(pos_ned, np.float32).reshape(-1)[:2]
        obs = env.reset(
            layout=dict(
                start_pos_ned=pos,
                start_heading_rad=np.float32(heading_rad),
                obstacles_ned=self.obstacles,
                obstacle_radii_m=self.radii,
                current_ned_mps=np.zeros(2, np.float32),
            )
        )
        path, actions = [pos.astype(np.float64).tolist()], []
        outcome = task.RUNNING
        for _ in range(max(1, int(horizon_steps))):
            a = int(np.argmax(self.policy.probs(obs)))
            obs, _, terminated, truncated, info = env.step(a)
            path.append(np.asarray(env.pos_ned, np.float64).tolist())
            actions.append(a)
            if terminated or truncated:
                outcome = int(info["outcome"])
                break
        return {"path_ned": path, "actions": actions, "outcome": task.OUTCOME_NAMES[outcome]}


def predict_path(
    policy, config, obstacles_ned, radii_m, pos_ned, heading_rad, horizon_steps: int = 50
) -> dict:
    """One prediction (see :class:`Predictor`): ``{"path_ned": [[n, e], ...] (start
    included), "actions": [...], "outcome": "success" | ... | "running"}`` ("running":
    the horizon ended first)."""
    return Predictor(policy, config, obstacles_ned, radii_m)(pos_ned, heading_rad, horizon_steps)


def _prefix(path: np.ndarray, length_m: float) -> np.ndarray:
    """The polyline ``path`` ``(L, 2)`` cut after an arc length ``length_m`` (>= 1 point)."""
    if len(path) < 2 or length_m <= 0:
        return path[:1]
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    if length_m >= cum[-1]:
        return path
    i = int(np.searchsorted(cum, length_m, side="right"))  # cum[i-1] <= length < cum[i]
    f = (length_m - cum[i - 1]) / max(seg[i - 1], 1e-12)
    end = path[i - 1] + f * (path[i] - path[i - 1])
    return np.vstack([path[:i], end[None]])


def point_polyline_distance(point, line) -> float:
    """Distance from ``point`` ``(2,)`` to the polyline ``line`` ``(L, 2)``, L >= 1."""
    p = np.asarray(point, np.float64).reshape(2)
    line = np.asarray(line, np.float64).reshape(-1, 2)
    if len(line) == 1:
        return float(np.linalg.norm(p - line[0]))
    a, b = line[:-1], line[1:]
    ab = b - a
    s = np.clip(np.sum((p - a) * ab, axis=1) / np.maximum(np.sum(ab * ab, axis=1), 1e-12), 0, 1)
    return float(np.min(np.linalg.norm(a + s[:, None] * ab - p, axis=1)))


def divergence_m(path_ned, speed_mps: float, elapsed_s: float, pos_ned) -> float:
    """Distance from ``pos_ned`` to the part of the predicted path ``path_ned`` the twin has
    covered ``elapsed_s`` after the decision, moving at ``speed_mps`` (module docstring)."""
    path = np.asarray(path_ned, np.float64).reshape(-1, 2)
    return point_polyline_distance(pos_ned, _prefix(path, speed_mps * max(0.0, elapsed_s)))


# ---- the model ----------------------------------------------------------------------------
class TwinModel:
    """What the page shows, built from mission-log records (``feed``) in order.

    ``policy`` (a :class:`~jaxrov.export.NumpyPolicy`, optional: without it there is no
    prediction, only the logged ``shadow`` run); ``divergence_m`` the alarm threshold, m;
    ``horizon_steps`` the prediction's length limit.

    ``static`` holds the mission geometry (from the ``start`` record), ``trail`` the
    accepted fixes ``[n, e]``, ``fixes`` every position fix ``[n, e, accepted]``, ``state``
    the latest values (see :meth:`state`). ``epoch`` changes whenever ``trail``/``fixes``
    are rebuilt (a new ``start`` record), so a client holding a prefix knows to start over.
    """

    def __init__(self, policy=None, divergence_m: float = 1.0, horizon_steps: int = 50):
        if not (math.isfinite(divergence_m) and divergence_m > 0):
            raise ValueError(
                f"divergence_m must be a positive number of metres, got {divergence_m}"
            )
        if int(horizon_steps) < 1:
            raise ValueError(f"horizon_steps must be >= 1, got {horizon_steps}")
        self.policy = policy
        self.divergence_threshold_m = float(divergence_m)
        self.horizon_steps = int(horizon_steps)
        self.epoch = 0
        self.reset()

    def reset(self) -> None:
        self.epoch += 1
        self.static: dict = {}
        self.static_version = 0
        self.trail: list = []
        self.fixes: list = []
        self.records = 0
        self.kinds: dict = {}
        self.config = None
        self.predictor = None
        self.predictor_error = None
        self.t = None
        self.last_kind = None
        self.pose = None  # (n, e, heading) latest accepted
        self.depth = None
        self.t_fix = None
        self.rejected_fixes = 0
        self.link: dict = {}
        self.link_t = None
        self.last_reject = None
        self.safety = {"state": None, "reason": None}
        self.end = None
        self.decision = None  # dict of the last decision, for the page
        self.command = None
        self.gate = None
        self.shadow = None
        self.prediction = None  # dict(path_ned, actions, outcome, t, index, agrees)
        self.divergence = None
        self.alarm = False
        self.alarm_count = 0
        self.alarm_last_t = None
        self.divergence_max = None
        self.sonar = None  # dict(returns_ned, t, map_obstacles_ned, map_obstacle_radii_m)
        self.predictions = 0
        self.prediction_ms = None
        self._pred_cache: dict = {}
        self._start_key = None

    # ---- feeding ------------------------------------------------------------------------
    def feed(self, rec: dict) -> None:
        if not isinstance(rec, dict):
            return
        kind = rec.get("kind")
        t = _num(rec.get("t"))
        if kind == "start":
            # A replay that seeks re-feeds the same log: keep the predictions made for it.
            key = json.dumps([rec.get("mission"), rec.get("config")], sort_keys=True, default=str)
            cache = self._pred_cache if key == self._start_key else {}
            self.reset()
            self._pred_cache, self._start_key = cache, key
            self._start(rec)
        self.records += 1
        self.kinds[kind] = self.kinds.get(kind, 0) + 1
        if t is not None:
            self.t = t
        self.last_kind = kind
        for name in (
            "telemetry_age_s",
            "heartbeat_age_s",
            "rejected_frames",
            "foreign_frames",
            "rejected_fixes",
            "signature_rejects",
        ):
            v = _get(rec, name)
            if v is not None:
                self.link[name] = _num(v)
                self.link_t = t
        st = _get(rec, "safety_state")
        if st is not None:
            self.safety["state"] = str(st)
            reason = _get(rec, "safety_reason")
            if reason is not None:
                self.safety["reason"] = str(reason)
        sf = rec.get("safety")
        if kind != "safety" and isinstance(sf, dict) and sf.get("state") is not None:
            self.safety = {**self.safety, "state": sf.get("state"), "reason": sf.get("reason")}
        if rec.get("last_exit_reason") is not None:
            self.safety = {**self.safety, "last_event": rec.get("last_exit_reason")}
        if any(k in rec for k in SONAR_FIELDS):
            self._sonar(rec, t)
        handler = getattr(self, f"_on_{kind}", None) if isinstance(kind, str) else None
        if handler is not None:
            handler(rec, t)

    def _start(self, rec: dict) -> None:
        from jaxrov.export import config_from_dict

        mission = rec.get("mission") if isinstance(rec.get("mission"), dict) else {}
        cfg = None
        try:
            cfg = config_from_dict(rec["config"])
        except Exception as e:  # noqa: BLE001 - any unusable config: geometry from the mission
            self.predictor_error = f"no usable task configuration in the start record ({e})"
        self.config = cfg
        ws = mission.get("workspace_ned") or (cfg.workspace_ned if cfg else None)
        obstacles = mission.get("obstacles_ned") or []
        radii = mission.get("obstacle_radii_m") or []
        s = {
            "name": mission.get("name"),
            "workspace_ned": ws,
            "obstacles_ned": obstacles,
            "obstacle_radii_m": radii,
            "safety_radius_m": mission.get("safety_radius_m")
            if mission.get("safety_radius_m") is not None
            else (cfg.safety_radius_m if cfg else None),
            "geofence_margin_m": mission.get("geofence_margin_m"),
            "depth_m": mission.get("depth_m"),
            "time_scale": rec.get("time_scale"),
            "url": rec.get("url"),
            "policy_info": rec.get("policy_info"),
            "divergence_threshold_m": self.divergence_threshold_m,
            "has_policy": self.policy is not None,
        }
        if cfg is not None:
            s.update(
                gate_ned=cfg.gate.tolist(),
                goal_ned=cfg.goal.tolist(),
                entry_ned=cfg.entry_side.tolist(),
                grid_distances_m=list(cfg.grid_distances_m),
                grid_directions_rad=list(cfg.grid_directions_rad),
                grid_speed_scales=list(cfg.grid_speed_scales),
                ray_angles_rad=list(cfg.ray_angles_rad),
                ray_max_m=cfg.ray_max_m,
                action_angles_rad=list(cfg.action_angles_rad),
                speed_mps=cfg.speed_mps,
                decision_period_s=cfg.decision_period_s,
            )
        self.static = to_json_safe(s)
        self.static_version += 1
        if self.policy is not None and cfg is not None:
            try:
                if self.policy.observation_size != cfg.observation_size:
                    raise ValueError(
                        f"the twin's policy takes {self.policy.observation_size} inputs, the "
                        f"mission's observation has {cfg.observation_size}"
                    )
                self.predictor = Predictor(self.policy, cfg, np.reshape(obstacles, (-1, 2)), radii)
            except Exception as e:  # noqa: BLE001 - no prediction, say why on the page
                self.predictor_error = f"no prediction: {e}"

    def _sonar(self, rec, t) -> None:
        s = dict(self.sonar or {})
        returns = _points(_get(rec, "sonar_returns_ned"), 3)
        if returns is not None:
            s.update(returns_ned=returns, t=t)
        raw = _get(rec, "map_obstacles_ned")
        if isinstance(raw, list):  # centres and radii paired first, then bad rows dropped
            radii = _get(rec, "map_obstacle_radii_m")
            radii = radii if isinstance(radii, list) else []
            pairs = [(c, radii[i] if i < len(radii) else None) for i, c in enumerate(raw)]
            keep = [(p[0], _num(r)) for c, r in pairs[-MAX_SONAR_POINTS:] if (p := _points([c], 2))]
            s.update(
                map_obstacles_ned=[c for c, _ in keep],
                map_obstacle_radii_m=[r for _, r in keep],
                map_t=t,
            )
        self.sonar = s or None

    def _on_telemetry(self, rec, t) -> None:
        pos = _xy(rec.get("pos_ned"))
        if pos is None:
            return
        accepted = rec.get("accepted", True) is not False
        self.fixes.append([pos[0], pos[1], bool(accepted)])
        if not accepted:
            self.rejected_fixes += 1
            self.last_reject = {"t": t, "reason": rec.get("reason")}
            return
        est = _xy(_get(rec, "est_pos_ned")) or pos
        self.trail.append(est)
        self.pose = (est[0], est[1], _num(rec.get("heading_rad")))
        p = rec.get("pos_ned")
        self.depth = _num(p[2]) if isinstance(p, (list, tuple)) and len(p) > 2 else self.depth
        self.t_fix = t
        self._diverge(est, t)

    def _on_setup(self, rec, t) -> None:
        pos = _xy(rec.get("pos_ned"))
        if pos is not None and self.pose is None:
            self.pose = (pos[0], pos[1], _num(rec.get("heading_rad")))

    def _on_status(self, rec, t) -> None:
        pose = rec.get("pose") if isinstance(rec.get("pose"), dict) else {}
        pos = _xy(pose.get("pos_ned"))
        if pos is not None and self.t_fix is None:  # no telemetry records: the 1 Hz pose
            self.pose = (pos[0], pos[1], _num(pose.get("heading_rad")))
            self.depth = _num(pose.get("depth_m"))
            self.trail.append(pos)
        cmd = rec.get("command")
        if isinstance(cmd, dict):
            self.command = {k: cmd.get(k) for k in ("mode", "vn", "ve", "yaw_rad")}
            self.command["t"] = t

    def _on_safety(self, rec, t) -> None:
        self.safety = {
            **self.safety,
            "state": rec.get("state"),
            "reason": rec.get("reason"),
            "exit_code": rec.get("exit_code"),
            "t": t,
        }

    def _on_end(self, rec, t) -> None:
        self.end = {
            k: rec.get(k) for k in ("exit_code", "exit_name", "reason", "decisions", "gate_reached")
        }
        self.end["t"] = t
        self.safety = {
            **self.safety,
            "state": rec.get("state") or "ended",
            "reason": rec.get("reason"),
        }
        for name in ("rejected_frames", "signature_rejects"):
            v = _get(rec, name)
            if v is not None:
                self.link[name] = _num(v)

    def _on_gate(self, rec, t) -> None:
        self.gate = {"t": t, "pos_ned": _xy(rec.get("pos_ned"))}

    def _on_command(self, rec, t) -> None:
        self.command = {k: rec.get(k) for k in ("mode", "vn", "ve", "yaw_rad", "sent")}
        self.command["t"] = t

    def _on_shadow(self, rec, t) -> None:
        traj = rec.get("trajectory_ned")
        self.shadow = {
            "path_ned": traj if isinstance(traj, list) else None,
            "outcome": rec.get("outcome"),
            "engine": rec.get("engine"),
        }

    def _on_decision(self, rec, t) -> None:
        # the state the decision was made from: the accepted estimate ("pose") when the
        # record has one, else the logged fix
        pose = rec.get("pose") if isinstance(rec.get("pose"), dict) else {}
        pos = _xy(pose.get("pos_ned")) or _xy(rec.get("pos_ned"))
        heading = _num(pose.get("heading_rad"))
        if heading is None:
            heading = _num(rec.get("heading_rad"))
        if pos is not None:
            self._diverge(pos, t)  # the end of the last interval, against the old prediction
        obs = rec.get("obs")
        cfg = self.config
        grid, rays = None, None
        if cfg is not None and pos is not None and heading is not None:
            o = None
            if isinstance(obs, list) and len(obs) == cfg.observation_size:
                o = np.asarray([np.nan if v is None else v for v in obs], np.float64)
            elif self.static.get("obstacles_ned") is not None:
                o = task.observe(
                    cfg,
                    np.asarray(pos, np.float32),
                    np.float32(heading),
                    np.asarray(self.static["obstacles_ned"], np.float32).reshape(-1, 2),
                    np.asarray(self.static["obstacle_radii_m"], np.float32).reshape(-1),
                    pos_std_m=np.float32(rec.get("pos_std_m") or 0.0),
                ).astype(np.float64)
            if o is not None:
                n_grid = int(np.prod(cfg.grid_shape))
                grid = (o[2 : 2 + n_grid] > 0.5).astype(int).reshape(cfg.grid_shape).tolist()
                # the boundary rays only (a policy with path cues observes more after them)
                rays = o[2 + n_grid : 2 + n_grid + len(cfg.ray_angles_rad)].tolist()
        self.decision = to_json_safe(
            {
                "t": t,
                "index": rec.get("index"),
                "pos_ned": pos,
                "heading_rad": heading,
                "action": rec.get("action"),
                "policy_action": rec.get("policy_action"),
                "filtered": rec.get("filtered"),
                "raw_pos_ned": _xy(rec.get("pos_ned")),
                "probs": rec.get("probs"),
                "delta_theta_rad": rec.get("delta_theta_rad"),
                "target_heading_rad": rec.get("target_heading_rad"),
                "compute_us": rec.get("compute_us"),
                "shield_mask": _get(rec, "shield_mask"),
                "grid": grid,
                "rays": rays,
            }
        )
        self.divergence = 0.0 if pos is not None else None
        self.alarm = False
        if self.predictor is None or pos is None or heading is None:
            self.prediction = None
            return
        key = (t, pos[0], pos[1], heading)
        pred = self._pred_cache.get(key)
        if pred is None:
            t0 = time.perf_counter()
            try:
                pred = self.predictor(pos, heading, self.horizon_steps)
            except Exception as e:  # noqa: BLE001 - a broken prediction must not stop the twin
                self.predictor_error = f"prediction failed: {type(e).__name__}: {e}"
                self.prediction = None
                return
            self.prediction_ms = (time.perf_counter() - t0) * 1e3
            self.predictions += 1
            if len(self._pred_cache) < 100000:
                self._pred_cache[key] = pred
        # the twin runs the bare policy: compare with the policy's own choice (before any
        # action filter / shield) when the record has it
        action = rec.get("policy_action", rec.get("action"))
        agrees = None if action is None or not pred["actions"] else pred["actions"][0] == action
        self.prediction = {**pred, "t": t, "index": rec.get("index"), "agrees": agrees}

    def _diverge(self, pos, t) -> None:
        p = self.prediction
        if p is None or t is None or self.config is None:
            return
        d = divergence_m(p["path_ned"], self.config.speed_mps, t - p["t"], pos)
        self.divergence = d
        self.divergence_max = d if self.divergence_max is None else max(self.divergence_max, d)
        alarm = d > self.divergence_threshold_m
        if alarm and not self.alarm:
            self.alarm_count += 1
        if alarm:
            self.alarm_last_t = t
        self.alarm = alarm

    # ---- output -------------------------------------------------------------------------
    def state(self, now_t: float | None = None) -> dict:
        """The latest values, JSON-safe (``None`` where unknown). ``now_t``: the mission time
        now (live: extrapolated from the last record by the wall clock; replay: the playback
        time), so the telemetry age grows while no fix arrives; default the last record's."""
        now = self.t if now_t is None or self.t is None else max(self.t, float(now_t))
        since = 0.0 if now is None or self.link_t is None else max(0.0, now - self.link_t)
        # ages carried by records (the loop's own), grown by the time since that record;
        # the telemetry age also from the last accepted fix: the fresher evidence wins
        rec_age = self.link.get("telemetry_age_s")
        ages = [] if rec_age is None else [(rec_age + since, "record")]
        if now is not None and self.t_fix is not None:
            ages.append((max(0.0, now - self.t_fix), "log"))
        tel_age, tel_src = min(ages) if ages else (None, None)
        hb_age = self.link.get("heartbeat_age_s")
        hb_age = None if hb_age is None else hb_age + since
        pred = self.prediction
        return to_json_safe(
            {
                "t": self.t,
                "records": self.records,
                "last_kind": self.last_kind,
                "pose": None
                if self.pose is None
                else {"pos_ned": self.pose[:2], "heading_rad": self.pose[2], "depth_m": self.depth},
                "safety": self.safety,
                "end": self.end,
                "gate": self.gate,
                "command": self.command,
                "decision": self.decision,
                "decisions": self.kinds.get("decision", 0),
                "link": {
                    "telemetry_age_s": tel_age,
                    "telemetry_age_source": tel_src,
                    "heartbeat_age_s": hb_age,
                    "rejected_frames": self.link.get("rejected_frames"),
                    "signature_rejects": self.link.get("signature_rejects"),
                    "foreign_frames": self.link.get("foreign_frames"),
                    "rejected_fixes": self.link.get("rejected_fixes", self.rejected_fixes),
                    "last_reject": self.last_reject,
                },
                "shadow": self.shadow,
                "sonar": self.sonar,
                "twin": {
                    "path_ned": None if pred is None else pred["path_ned"],
                    "outcome": None if pred is None else pred["outcome"],
                    "from_t": None if pred is None else pred["t"],
                    "agrees": None if pred is None else pred["agrees"],
                    "divergence_m": self.divergence,
                    "threshold_m": self.divergence_threshold_m,
                    "alarm": self.alarm,
                    "alarm_count": self.alarm_count,
                    "alarm_last_t": self.alarm_last_t,
                    "divergence_max_m": self.divergence_max,
                    "predictions": self.predictions,
                    "prediction_ms": self.prediction_ms,
                    "error": self.predictor_error,
                    "has_policy": self.policy is not None,
                },
            }
        )
