"""jaxrov: learning, testing and flying obstacle-avoidance policies for the BlueROV2.

Importing the package is light: it imports neither JAX nor gymnax (the vehicle side,
:mod:`jaxrov.deploy`, runs without JAX). It makes ``gymnax.make("jaxrov/Corridor-v0")``
work: if gymnax is already imported its ids are registered now, otherwise a small import
hook registers them right after gymnax's own import runs.
"""

import importlib.abc
import sys


def _register_gymnax_ids() -> None:
    from jaxrov import _gymnax_registration

    _gymnax_registration.register()


class _RegisterAfterLoad(importlib.abc.Loader):
    """gymnax's own loader, then the registration."""

    def __init__(self, loader):
        self._loader = loader

    def create_module(self, spec):
        return self._loader.create_module(spec)

    def exec_module(self, module):
        self._loader.exec_module(module)
        sys.meta_path[:] = [f for f in sys.meta_path if not isinstance(f, _GymnaxImportHook)]
        _register_gymnax_ids()


class _GymnaxImportHook(importlib.abc.MetaPathFinder):
    """Finds ``gymnax`` with the other finders and wraps its loader. It stays until gymnax
    is actually loaded (a bare ``importlib.util.find_spec("gymnax")`` does not end it)."""

    def find_spec(self, fullname, path, target=None):
        if fullname != "gymnax":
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
            spec.loader = _RegisterAfterLoad(spec.loader)
        return spec


if "gymnax" in sys.modules:
    _register_gymnax_ids()
elif not any(isinstance(f, _GymnaxImportHook) for f in sys.meta_path):
    sys.meta_path.insert(0, _GymnaxImportHook())
