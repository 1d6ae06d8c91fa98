"""jaxrov: learning, testing and flying obstacle-avoidance policies for the BlueROV2.

Importing the package is light: it imports neither JAX, gymnax nor Gymnasium (the vehicle
side, :mod:`jaxrov.deploy`, runs with NumPy and pymavlink alone). It makes
``gymnax.make("jaxrov/Corridor-v0")`` and ``gymnasium.make("jaxrov/Corridor-v0")`` work (and
the density variants, :data:`jaxrov.registration.ENV_IDS`): for a library already imported
the ids are registered now, otherwise a small import hook registers them right after that
library's own import has run.
"""

import importlib.abc
import sys

from jaxrov import registration


class _RegisterAfterLoad(importlib.abc.Loader):
    """The library's own loader, then our registration."""

    def __init__(self, loader, name: str):
        self._loader = loader
        self._name = name

    def create_module(self, spec):
        return self._loader.create_module(spec)

    def exec_module(self, module):
        self._loader.exec_module(module)
        _ImportHook.pending.discard(self._name)
        if not _ImportHook.pending:
            sys.meta_path[:] = [f for f in sys.meta_path if not isinstance(f, _ImportHook)]
        registration.REGISTER[self._name]()


class _ImportHook(importlib.abc.MetaPathFinder):
    """Finds a registry library (gymnax, gymnasium) with the other finders and wraps its
    loader. It stays until the library is actually loaded (a bare
    ``importlib.util.find_spec`` does not end it)."""

    pending: set = set()

    def find_spec(self, fullname, path, target=None):
        if fullname not in self.pending:
            return None
        for finder in sys.meta_path:
            if finder is self or not hasattr(finder, "find_spec"):
                continue
            spec = finder.find_spec(fullname, path, target)
            if spec is not None:
                break
        else:
            return None  # not installed: the import fails as it would without jaxrov
        if spec.loader is not None:
            spec.loader = _RegisterAfterLoad(spec.loader, fullname)
        return spec


for _name, _register in registration.REGISTER.items():
    if _name in sys.modules:
        _register()
    else:
        _ImportHook.pending.add(_name)
if _ImportHook.pending and not any(isinstance(f, _ImportHook) for f in sys.meta_path):
    sys.meta_path.insert(0, _ImportHook())
