"""The frozen policy as plain NumPy weights (``policy.npz``) and its NumPy runtime.

Importing this module never imports JAX, so the deployment loop can run a trained policy
on a companion computer with NumPy alone. The file holds everything needed to rebuild the
observation the policy was trained on and to check it matches a mission:

* ``format_version``: int, :data:`FORMAT_VERSION`; other versions are refused.
* ``meta_json``: JSON with the task configuration (``config``: every
  :class:`~jaxrov.task.CorridorConfig` field), the observation/action specification
  (``spec``), the network description (``activation``, ``hidden_sizes``) and free-form
  ``info`` (run, steps, ...), and ``shield`` (optional): the safety shield's settings
  (:meth:`jaxrov.shield.ShieldConfig.as_dict`) the policy was trained with, which
  :meth:`NumpyPolicy.shielded_act` applies; ``estimator`` (optional): the state
  estimator's parameters the policy was trained to observe through
  (:func:`jaxrov.estimator.params_to_dict`; the vehicle runs the same filter with
  them, ``deploy.run --estimator auto``), and ``disturbance`` (optional): the randomised
  world it was trained over (:func:`jaxrov.disturbance.as_dict`, a record for the reader).
* ``obs_mean``, ``obs_var`` ``(D,)`` float32 and ``obs_clip``: running observation
  statistics; the network sees ``clip((obs - mean) / sqrt(var + eps), -clip, clip)``.
* ``actor_w{i}`` ``(in, out)``, ``actor_b{i}`` ``(out,)``: the actor MLP, tanh between
  layers, logits over the discrete heading changes at the end.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence

import numpy as np

from jaxrov import shield as shield_mod
from jaxrov.obsnorm import OBS_NORM_EPS
from jaxrov.task import CorridorConfig

FORMAT_VERSION = 1


class PolicyFileError(ValueError):
    """A policy file that cannot be used: missing, corrupt, wrong version or shape."""


def config_to_dict(config: CorridorConfig) -> dict:
    d = dataclasses.asdict(config)
    return json.loads(json.dumps(d))  # tuples -> lists, floats stay exact


def config_from_dict(d: dict) -> CorridorConfig:
    known = {f.name for f in dataclasses.fields(CorridorConfig)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise PolicyFileError(f"unknown configuration field(s) in policy file: {unknown}")
    return CorridorConfig(**d)


def save_policy(
    path: str | os.PathLike,
    layers: Sequence[tuple[np.ndarray, np.ndarray]],
    obs_mean: np.ndarray,
    obs_var: np.ndarray,
    config: CorridorConfig,
    obs_clip: float = 10.0,
    info: dict | None = None,
    shield: dict | None = None,
    estimator: dict | None = None,
    disturbance: dict | None = None,
) -> str:
    """Write ``policy.npz``. ``layers`` are ``(kernel (in, out), bias (out,))`` pairs from
    the observation to the logits; ``shield``: the shield settings the policy was trained
    with (:meth:`~jaxrov.shield.ShieldConfig.as_dict`; checked here); ``estimator``: the
    state estimator's parameters its observation was built through (checked here as the
    vehicle will read them); ``disturbance``: the randomised world it was trained over (a
    JSON object, recorded as given). Returns the path."""
    layers = [(np.asarray(w, np.float32), np.asarray(b, np.float32)) for w, b in layers]
    d = config.observation_size
    if layers[0][0].shape[0] != d:
        raise ValueError(
            f"first layer takes {layers[0][0].shape[0]} inputs, the config's observation has {d}"
        )
    if layers[-1][0].shape[1] != config.num_actions:
        raise ValueError(
            f"last layer has {layers[-1][0].shape[1]} outputs, expected "
            f"{config.num_actions} actions"
        )
    meta = {
        "config": config_to_dict(config),
        "spec": config.observation_spec(),
        "activation": "tanh",
        "hidden_sizes": [int(w.shape[1]) for w, _ in layers[:-1]],
        "info": info or {},
    }
    if shield is not None:
        meta["shield"] = shield_mod.ShieldConfig.from_dict(shield).as_dict()
    if estimator is not None:
        from jaxrov import estimator as estimator_mod

        # Refuse what the vehicle would refuse, now rather than at the quay.
        estimator_mod.params_from_dict(estimator, "estimator")
        meta[estimator_mod.META_KEY] = dict(estimator)
    if disturbance is not None:
        if not isinstance(disturbance, dict):
            raise ValueError(f"disturbance must be a JSON object, got {disturbance!r:.80}")
        meta["disturbance"] = json.loads(json.dumps(disturbance))
    arrays = {
        "format_version": np.int64(FORMAT_VERSION),
        "meta_json": np.array(json.dumps(meta)),
        "obs_mean": np.asarray(obs_mean, np.float32).reshape(d),
        "obs_var": np.asarray(obs_var, np.float32).reshape(d),
        "obs_clip": np.float32(obs_clip),
    }
    for i, (w, b) in enumerate(layers):
        arrays[f"actor_w{i}"] = w
        arrays[f"actor_b{i}"] = b
    path = os.fspath(path)
    tmp = path + ".tmp.npz"
    np.savez(tmp, **arrays)
    os.replace(tmp, path)  # never leave a half-written policy behind
    return path


class NumpyPolicy:
    """A frozen policy that runs with NumPy only.

    ``logits(obs)``, ``probs(obs)`` and ``act(obs)`` (greedy) take ``(D,)`` or ``(B, D)``
    raw observations (as :func:`jaxrov.task.observe` builds them).
    """

    def __init__(self, layers, obs_mean, obs_var, obs_clip, meta):
        self.layers = [(np.asarray(w, np.float32), np.asarray(b, np.float32)) for w, b in layers]
        self.obs_mean = np.asarray(obs_mean, np.float32)
        self.obs_std = np.sqrt(np.asarray(obs_var, np.float32) + OBS_NORM_EPS).astype(np.float32)
        self.obs_clip = float(obs_clip)
        self.meta = meta
        self.config = config_from_dict(meta["config"])
        self.spec = meta["spec"]
        #: The shield the policy was trained with (meta ``shield``), or None.
        self.shield = (
            shield_mod.ShieldConfig.from_dict(meta["shield"]) if meta.get("shield") else None
        )

    @property
    def observation_size(self) -> int:
        return int(self.obs_mean.shape[0])

    @property
    def num_actions(self) -> int:
        return int(self.layers[-1][0].shape[1])

    @property
    def action_angles_rad(self) -> np.ndarray:
        return np.asarray(self.config.action_angles_rad, np.float64)

    @classmethod
    def load(cls, path: str | os.PathLike) -> NumpyPolicy:
        path = os.fspath(path)
        if not os.path.isfile(path):
            raise PolicyFileError(f"policy file not found: {path}")
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except Exception as e:  # noqa: BLE001 - any unreadable file is the same error
            raise PolicyFileError(f"{path} is not a readable policy .npz file ({e})") from e
        try:
            return cls._from_arrays(path, data)
        except PolicyFileError:
            raise
        except (TypeError, ValueError, KeyError, IndexError, OverflowError, RecursionError) as e:
            raise PolicyFileError(f"{path}: malformed policy file ({type(e).__name__}: {e})") from e

    @classmethod
    def _from_arrays(cls, path: str, data: dict) -> NumpyPolicy:
        """Check every field of a loaded ``policy.npz`` (see the module docstring)."""
        if "format_version" not in data:
            raise PolicyFileError(f"{path} has no format_version: not a jaxrov policy file")
        fv = data["format_version"]
        if fv.shape != () or fv.dtype.kind not in "iu":
            raise PolicyFileError(
                f"{path}: format_version must be an integer scalar, found {fv.dtype} {fv.shape}"
            )
        version = int(fv)
        if version != FORMAT_VERSION:
            raise PolicyFileError(
                f"{path} has policy format version {version}; this jaxrov "
                f"reads version {FORMAT_VERSION}. Re-export the policy."
            )
        if "meta_json" not in data:
            raise PolicyFileError(f"{path} is missing field 'meta_json'")
        mj = data["meta_json"]
        if mj.shape != () or mj.dtype.kind not in "US":
            raise PolicyFileError(f"{path}: meta_json must be one JSON string, found {mj.dtype}")
        try:
            meta = json.loads(str(mj))
        except (ValueError, RecursionError) as e:
            raise PolicyFileError(f"{path}: meta_json is not valid JSON ({e})") from e
        if not isinstance(meta, dict):
            raise PolicyFileError(
                f"{path}: meta_json must be a JSON object, got {type(meta).__name__}"
            )
        for key in ("config", "spec"):
            if not isinstance(meta.get(key), dict):
                raise PolicyFileError(f"{path}: meta_json has no '{key}' object")
        d = meta["spec"].get("observation_size")
        if isinstance(d, bool) or not isinstance(d, int) or not 0 < d < 1_000_000:
            raise PolicyFileError(
                f"{path}: spec.observation_size must be a positive integer, got {d!r}"
            )
        if not isinstance(meta.get("info", {}), dict):
            raise PolicyFileError(f"{path}: meta_json 'info' must be an object")
        if meta.get("shield") is not None:
            if not isinstance(meta["shield"], dict):
                raise PolicyFileError(f"{path}: meta_json 'shield' must be an object")
            try:
                shield_mod.ShieldConfig.from_dict(meta["shield"])
            except (TypeError, ValueError) as e:
                raise PolicyFileError(f"{path}: meta_json 'shield': {e}") from e
        try:
            n = sum(1 for k in data if k.startswith("actor_w"))
            layers = [(data[f"actor_w{i}"], data[f"actor_b{i}"]) for i in range(n)]
            mean, var, clip = data["obs_mean"], data["obs_var"], data["obs_clip"]
        except KeyError as e:
            raise PolicyFileError(f"{path} is missing field {e}") from e
        if n == 0:
            raise PolicyFileError(f"{path} holds no actor layers")
        arrays = [mean, var, clip] + [a for wb in layers for a in wb]
        if any(a.dtype.kind not in "fiu" for a in arrays):
            raise PolicyFileError(f"{path}: weights and statistics must be numeric arrays")
        for i, (w, b) in enumerate(layers):
            if w.ndim != 2 or b.shape != (w.shape[1],):
                raise PolicyFileError(
                    f"{path}: layer {i} must be a (in, out) kernel and an (out,) bias, "
                    f"got {w.shape} and {b.shape}"
                )
        if clip.shape != () or not np.isfinite(clip) or not clip > 0:
            raise PolicyFileError(f"{path}: obs_clip must be one positive number, got {clip!r}")
        if mean.shape != (d,) or var.shape != (d,) or layers[0][0].shape[0] != d:
            raise PolicyFileError(
                f"{path}: observation size mismatch (spec {d}, statistics {mean.shape}, "
                f"first layer {layers[0][0].shape})"
            )
        for i in range(1, n):
            if layers[i][0].shape[0] != layers[i - 1][0].shape[1]:
                raise PolicyFileError(f"{path}: layer {i} input size does not match layer {i - 1}")
        if (
            not np.all(np.isfinite(mean))
            or not np.all(np.isfinite(var))
            or np.any(var < 0)
            or not all(np.all(np.isfinite(a)) for w, b in layers for a in (w, b))
        ):
            raise PolicyFileError(f"{path} holds non-finite weights or negative variances")
        try:
            policy = cls(layers, mean, var, clip, meta)
        except (TypeError, ValueError) as e:
            raise PolicyFileError(f"{path}: invalid configuration ({e})") from e
        if policy.config.observation_size != d or policy.num_actions != policy.config.num_actions:
            raise PolicyFileError(f"{path}: configuration does not match the network's shapes")
        return policy

    def normalise(self, obs) -> np.ndarray:
        obs = np.asarray(obs, np.float32)
        if obs.shape[-1] != self.observation_size:
            raise ValueError(
                f"observation has size {obs.shape[-1]}, the policy expects {self.observation_size}"
            )
        return np.clip((obs - self.obs_mean) / self.obs_std, -self.obs_clip, self.obs_clip)

    def logits(self, obs) -> np.ndarray:
        x = self.normalise(obs)
        for i, (w, b) in enumerate(self.layers):
            x = x @ w + b
            if i < len(self.layers) - 1:
                x = np.tanh(x)
        return x

    def probs(self, obs) -> np.ndarray:
        z = self.logits(obs)
        z = z - z.max(axis=-1, keepdims=True)
        e = np.exp(z)
        return e / e.sum(axis=-1, keepdims=True)

    def act(self, obs) -> np.ndarray:
        """Greedy action index (``argmax`` of the logits)."""
        return np.argmax(self.logits(obs), axis=-1)

    @property
    def shield_config(self) -> shield_mod.ShieldConfig:
        """The shield to apply: the recorded one, else the defaults."""
        return self.shield if self.shield is not None else shield_mod.ShieldConfig()

    def shielded_act(
        self, obs, pos_ned, heading_rad, obstacles_ned, radii_m, margin_m=None, shield=None
    ):
        """The greedy action through the safety shield, for one vehicle (NumPy only).

        ``obs`` (D,); the geometry the shield needs: the estimated ``pos_ned`` (2,) and
        ``heading_rad`` (the pose the observation was built from), ``obstacles_ned``
        (N, 2), true ``radii_m`` (N,). ``margin_m`` overrides the shield's margin (grow it
        with the estimate's uncertainty); ``shield`` overrides :attr:`shield_config`.
        Returns ``(action, proposed, intervened, any_safe)`` as Python values; when
        ``any_safe`` is False the vehicle must stop and hold (``action`` is then the
        simulation's least-unsafe fallback)."""
        proposed = int(self.act(obs))
        action, intervened, any_safe = shield_mod.filter_action(
            self.config,
            shield if shield is not None else self.shield_config,
            np.int64(proposed),
            np.asarray(pos_ned, np.float32),
            np.float32(heading_rad),
            np.asarray(obstacles_ned, np.float32),
            np.asarray(radii_m, np.float32),
            margin_m,
        )
        return int(action), proposed, bool(intervened), bool(any_safe)

    def jax_logits_fn(self):
        """The same policy as a pure ``jax.numpy`` function ``obs (..., D) -> logits``,
        for vectorised evaluation under ``jit``. Imports JAX only when called."""
        import jax.numpy as jnp

        layers = [(jnp.asarray(w), jnp.asarray(b)) for w, b in self.layers]
        mean, std, clip = jnp.asarray(self.obs_mean), jnp.asarray(self.obs_std), self.obs_clip

        def logits(obs):
            x = jnp.clip((obs - mean) / std, -clip, clip)
            for i, (w, b) in enumerate(layers):
                x = x @ w + b
                if i < len(layers) - 1:
                    x = jnp.tanh(x)
            return x

        return logits


def find_policy(path: str | os.PathLike | None = None, runs_dir: str = "runs") -> str:
    """Resolve a policy argument: a ``policy.npz``, a run folder holding one, or (None) the
    most recently written ``runs_dir/*/policy.npz``. Raises ``FileNotFoundError`` saying
    what was looked for and how to get a policy."""
    if path is None:
        found = [
            os.path.join(runs_dir, d, "policy.npz")
            for d in (os.listdir(runs_dir) if os.path.isdir(runs_dir) else [])
            if os.path.isfile(os.path.join(runs_dir, d, "policy.npz"))
        ]
        if not found:
            raise FileNotFoundError(
                f"no policy given and none found under {runs_dir}/*/policy.npz: train one "
                "(python -m jaxrov.ppo) or pass --policy PATH"
            )
        return max(found, key=os.path.getmtime)
    path = os.fspath(path)
    if os.path.isdir(path):
        f = os.path.join(path, "policy.npz")
        if not os.path.isfile(f):
            raise FileNotFoundError(f"run folder {path} holds no policy.npz")
        return f
    if not os.path.isfile(path):
        raise FileNotFoundError(f"policy file not found: {path}")
    return path
