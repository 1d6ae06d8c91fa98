"""The house's rules, read from the code's own imports (ast, nothing imported or run): no
import circle, entry points included; nothing outside ``jaxrov.deploy`` imports it and
``deploy`` never imports JAX; no private name crosses a module; ``ppo.py`` is PPO alone;
argparse lives in the command-line modules only; every console script resolves."""

import ast
import importlib
import os
import tomllib

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PKG = os.path.join(ROOT, "jaxrov")
CLI_MODULES = {"jaxrov.cli", "jaxrov.deploy.cli"}


def _modules() -> dict[str, str]:
    out = {}
    for dirpath, _, files in os.walk(PKG):
        for f in files:
            if f.endswith(".py"):
                path = os.path.join(dirpath, f)
                name = os.path.relpath(path, ROOT)[:-3].replace(os.sep, ".")
                out[name.removesuffix(".__init__")] = path
    return out


MODULES = _modules()


def _imports(name: str):
    """``(imported module, imported name or None, line)`` of every import in ``name``, at
    any depth (function-level imports count: they still make a circle)."""
    path = MODULES[name]
    package = name if path.endswith("__init__.py") else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(open(path).read(), path)):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, None, node.lineno
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            for a in node.names:
                full = f"{base}.{a.name}"
                if full in MODULES:
                    yield full, None, node.lineno
                else:
                    yield base, a.name, node.lineno


def _graph() -> dict[str, set[str]]:
    return {
        m: {t for t, _, _ in _imports(m) if t in MODULES and t != m and t != "jaxrov"}
        for m in MODULES
    }


def test_no_import_circle():
    graph, state, circles = _graph(), {}, []

    def visit(m, path):
        state[m] = "open"
        for t in sorted(graph[m]):
            if state.get(t) == "open":
                circles.append(path[path.index(t) :] + [t])
            elif t not in state:
                visit(t, path + [t])
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert not circles, circles


def test_the_vehicle_package_is_imported_by_nothing_below_it_and_imports_no_jax():
    up = [
        (m, t)
        for m in MODULES
        if not m.startswith("jaxrov.deploy") and not m.startswith("jaxrov.cli")
        for t, _, _ in _imports(m)
        if t.startswith("jaxrov.deploy")
    ]
    assert not up, up
    heavy = ("jax", "flax", "optax", "chex", "gymnax", "orbax", "jaxrov.ppo", "jaxrov.train")
    down = [
        (m, t, line)
        for m in MODULES
        if m.startswith("jaxrov.deploy")
        for t, _, line in _imports(m)
        if any(t == h or t.startswith(h + ".") for h in heavy)
    ]
    assert not down, down


def test_no_private_name_crosses_a_module():
    crossing = []
    for m in MODULES:
        aliases = {}
        for t, name, line in _imports(m):
            if name is not None and name.startswith("_") and t in MODULES:
                crossing.append((m, f"{t}.{name}", line))
            if name is None and t in MODULES:
                aliases[t.rpartition(".")[2]] = t
        tree = ast.parse(open(MODULES[m]).read())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom | ast.Import):
                for a in node.names:
                    full = f"{node.module}.{a.name}" if isinstance(node, ast.ImportFrom) else a.name
                    if a.asname and full in MODULES:
                        aliases[a.asname] = full
            if (
                isinstance(node, ast.Attribute)
                and isinstance(node.value, ast.Name)
                and node.value.id in aliases
                and node.attr.startswith("_")
                and not node.attr.startswith("__")
            ):
                crossing.append((m, f"{aliases[node.value.id]}.{node.attr}", node.lineno))
        crossing += [(m, m, 0)] if m.rpartition(".")[2].startswith("_") and "__" not in m else []
    assert not crossing, crossing


def test_ppo_is_the_algorithm_alone():
    with open(MODULES["jaxrov.ppo"]) as f:
        assert len(f.read().splitlines()) <= 600
    allowed_roots = {"jax", "flax", "optax", "chex", "numpy", "__future__"}
    allowed_project = {"jaxrov.networks", "jaxrov.distributions", "jaxrov.mesh"}
    allowed_project |= {"jaxrov.hparams"}
    stdlib = {"dataclasses", "functools", "math", "collections", "typing", "runpy"}
    bad = [
        (t, line)
        for t, _, line in _imports("jaxrov.ppo")
        if t not in allowed_project and t.split(".")[0] not in allowed_roots | stdlib
    ]
    assert not bad, bad
    # and what it imports knows no corridor either
    for dep in allowed_project:
        assert not [t for t in _graph()[dep] if t in ("jaxrov.task", "jaxrov.env")], dep


def test_argparse_lives_in_the_command_line_modules_only():
    users = [
        m
        for m in MODULES
        for t, _, _ in _imports(m)
        if t == "argparse" and not any(m == c or m.startswith(c + ".") for c in CLI_MODULES)
    ]
    assert not users, users


def test_every_console_script_resolves_to_a_callable():
    with open(os.path.join(ROOT, "pyproject.toml"), "rb") as f:
        scripts = tomllib.load(f)["project"]["scripts"]
    assert {"jaxrov-train", "jaxrov-eval", "jaxrov-deploy"} <= set(scripts)
    for name, target in scripts.items():
        module, _, attr = target.partition(":")
        assert callable(getattr(importlib.import_module(module), attr)), name


@pytest.mark.parametrize("module", ["jaxrov.ppo", "jaxrov.train", "jaxrov.eval"])
def test_design_card_entry_points_hand_over_to_the_cli_without_importing_it(module):
    """``python -m jaxrov.ppo`` (and ``train``, ``eval``) run their command through runpy:
    the module names its command as a string, so the library never imports the CLI."""
    assert not [t for t, _, _ in _imports(module) if t.startswith("jaxrov.cli")]
    with open(MODULES[module]) as f:
        assert 'runpy.run_module("jaxrov.cli.' in f.read()
