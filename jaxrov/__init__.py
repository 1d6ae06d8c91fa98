"""jaxrov: learning, testing and flying obstacle-avoidance policies for the BlueROV2.

Importing the package registers the Gymnasium ids ``jaxrov/Corridor-v0`` (and the density
variants) when Gymnasium is installed; it imports no JAX and nothing else heavy, so the
vehicle install (NumPy and pymavlink only) imports it as cheaply as before.
"""

import importlib.util as _importlib_util

if _importlib_util.find_spec("gymnasium") is not None:
    try:
        from jaxrov import gymnasium_env as _gymnasium_env  # noqa: F401 (registers the ids)
    except ImportError as _exc:  # a broken Gymnasium must not stop the rest of jaxrov
        import warnings as _warnings

        _warnings.warn(
            f"Gymnasium is installed but jaxrov's Gymnasium ids could not be registered: {_exc}",
            stacklevel=2,
        )
