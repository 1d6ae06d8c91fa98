"""The JSONL mission log, and a hook for live subscribers (a supervisor, the browser twin).

One record per line, flushed as written (a crash keeps the log). Every record is a JSON
object ``{"kind": ..., "t": mission seconds, **fields}``; non-finite floats are written as
``null``. Record kinds (fields are only ever added, never renamed):

* ``start``: mission, config, policy_info, options, time_scale, estimator (mode
  ``passthrough`` | ``kalman``, source, params, update_period_s), url, signed, vehicle
  (system/component id we pinned to);
* ``setup``: event (``telemetry``, ``armed``, ``guided``, ``restored``...), pos_ned,
  heading_rad;
* ``telemetry``: pos_ned (n, e, d), heading_rad, stamp_s, accepted, reason (why a sample
  was not accepted; absent when accepted);
* ``decision``: index, pos_ned (raw fix n, e, d), heading_rad, pose (accepted estimate:
  pos_ned, heading_rad), obs, action, probs, delta_theta_rad, target_heading_rad, command
  (vn, ve, vd, yaw_rad), compute_us, dry_run, filtered (what the action filter said),
  safety (state, reason), link (health, see below); estimate (what the observation was
  built from: pos_ned (n, e), heading_rad, pos_std_m, heading_std_rad, 1-sigma), fix_gate
  (the filter step at this decision: ``accepted`` | ``rejected`` | ``restart`` by its
  Mahalanobis gate, ``no-fix`` when no fix came since the last step, ``passthrough``),
  fix_stamp_s (vehicle time of the newest accepted fix);
* ``command``: mode (motion | hold | gate-hold | stop), vn, ve, yaw_rad, sent;
* ``safety``: state, reason, exit_code (a transition);
* ``status``: once per mission second: pose, raw_fix, command, safety, last_exit_reason,
  decisions, link;
* ``gate``: pos_ned;
* ``shield`` / ``plan``: the safety shield's and the viability filter's view of each
  decision (:mod:`jaxrov.deploy.shielding`, :mod:`jaxrov.deploy.planning`);
* ``shadow``: the digital twin's rollout (see :func:`jaxrov.deploy.loop.shadow_run`);
* ``end``: exit_code, exit_name, reason, decisions, gate_reached, bad_messages,
  signature_rejects, link_errors, safety_events, link, guarded_commands, estimator_gate
  (filter steps by gate result).

``link`` (link health) is ``{"telemetry_age_s", "heartbeat_age_s", "bad_frames",
"foreign_frames", "rejected_fixes", "signature_rejects"}``.

Subscribers: ``MissionLog(path, subscribers=[fn])`` or :meth:`MissionLog.subscribe`; each
``fn(record)`` gets every record (the dict exactly as written, after JSON cleaning) right
after it is written, in the loop's thread: keep it quick. A subscriber that raises is
reported once on stderr and dropped; it never disturbs the loop.
"""

from __future__ import annotations

import json
import math
import os
import sys

import numpy as np


def clean(x):
    """JSON-safe copy: arrays -> lists, non-finite floats -> None."""
    if isinstance(x, dict):
        return {k: clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return clean(x.tolist())
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if math.isfinite(v) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


class MissionLog:
    """JSONL mission log (``path`` None: nothing written, subscribers still called)."""

    def __init__(self, path: str | os.PathLike | None, subscribers=()):
        self.path = None if path is None else os.fspath(path)
        self._f = None
        self._subscribers = list(subscribers)
        if self.path is not None:
            os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
            self._f = open(self.path, "w", buffering=1)

    def subscribe(self, fn) -> None:
        """Call ``fn(record)`` after every record is written."""
        self._subscribers.append(fn)

    def write(self, kind: str, t: float, **fields) -> dict:
        """Write one record; returns it (as written)."""
        rec = clean({"kind": kind, "t": round(float(t), 4), **fields})
        if self._f is not None:
            self._f.write(json.dumps(rec) + "\n")
        for fn in list(self._subscribers):
            try:
                fn(rec)
            except Exception as e:  # noqa: BLE001 - a subscriber never disturbs the loop
                self._subscribers.remove(fn)
                name = getattr(fn, "__qualname__", repr(fn))
                print(
                    f"warning: mission-log subscriber {name} raised {type(e).__name__}: {e}; "
                    "it is dropped (the mission goes on)",
                    file=sys.stderr,
                    flush=True,
                )
        return rec

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None


def read_log(path) -> list[dict]:
    """The records of a mission log (skips a truncated last line)."""
    out = []
    with open(path) as f:
        for line in f:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return out
