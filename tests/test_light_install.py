"""The vehicle install: ``pip install jaxrov`` (no extras) into a fresh venv, NumPy and
pymavlink only, then a NumPy-fitted policy flown by ``python -m jaxrov.deploy.run --sim``.

Needs a package index to install numpy and pymavlink from (~25-30 s here, most of it pip
building the project and unpacking NumPy). Offline, deselect it with ``-m "not network"``;
when the index cannot be reached it skips itself with that reason, except where ``CI`` or
``JAXROV_NETWORK_TESTS`` is set, where it must run (and fails if it cannot).
"""

import json
import os
import shutil
import socket
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

pytestmark = [pytest.mark.network, pytest.mark.slow]


def _index_reachable(host="pypi.org", port=443, timeout=3.0) -> bool:
    try:
        socket.create_connection((host, port), timeout).close()
        return True
    except OSError:
        return False


def _run(cmd, cwd, timeout):
    # No PYTHONPATH: the fresh venv must import the *installed* package, not this checkout.
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    r = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{cmd} failed ({r.returncode}):\n{r.stdout}\n{r.stderr}"
    return r


def test_vehicle_install_without_jax_flies_the_sim(tmp_path):
    must_run = bool(os.environ.get("CI") or os.environ.get("JAXROV_NETWORK_TESTS"))
    if not must_run and not _index_reachable():
        pytest.skip(
            "offline: PyPI is unreachable, so numpy/pymavlink cannot be installed into a "
            "fresh venv (CI runs this test; deselect with -m 'not network')"
        )
    # Only what a user's `pip install <repo>` builds from: no runs/, notebooks, caches, and
    # no build/ or egg-info left behind in the checkout.
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(os.path.join(ROOT, name), src / name)
    shutil.copytree(
        os.path.join(ROOT, "jaxrov"),
        src / "jaxrov",
        ignore=shutil.ignore_patterns("__pycache__", "*.pyc"),
    )
    venv = tmp_path / "venv"
    # A venv without its own pip, installed into by this interpreter's pip (--python):
    # measured ~5 s faster than bootstrapping pip into it, same result.
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], tmp_path, 120)
    py = str(venv / ("Scripts/python.exe" if os.name == "nt" else "bin/python"))
    _run(
        [
            sys.executable,
            "-m",
            "pip",
            "--python",
            py,
            "install",
            "-q",
            "--disable-pip-version-check",
            str(src),
        ],
        tmp_path,
        600,
    )
    probe = _run(
        [
            py,
            "-c",
            "import importlib.util as u, json, sys\n"
            "import jaxrov, jaxrov.deploy.run, jaxrov.deploy.report, jaxrov.numpy_env\n"
            "names = ('jax', 'flax', 'optax', 'scipy', 'matplotlib', 'gymnasium')\n"
            "print(json.dumps({'found': [n for n in names if u.find_spec(n)],\n"
            "                  'file': jaxrov.__file__}))",
        ],
        tmp_path,
        120,
    )
    out = json.loads(probe.stdout.strip().splitlines()[-1])
    assert out["found"] == [], f"the light install pulled in {out['found']}"
    assert str(venv) in out["file"]  # the installed copy, not the checkout
    # A policy fitted by the NumPy imitation fitter, in that venv.
    pol = tmp_path / "policy.npz"
    _run(
        [
            py,
            "-c",
            "import sys\n"
            "from jaxrov.imitation import fit_imitation_policy\n"
            "from jaxrov.export import save_policy\n"
            "from jaxrov.task import CorridorConfig\n"
            "c = CorridorConfig()\n"
            "layers, mean, var, _ = fit_imitation_policy(c, seed=0, samples=12000, epochs=8,\n"
            "                                            dagger_rounds=2)\n"
            f"save_policy({str(pol)!r}, layers, mean, var, c, info={{'kind': 'imitation-demo'}})\n"
            "assert 'jax' not in sys.modules\n",
        ],
        tmp_path,
        300,
    )
    log = tmp_path / "mission.jsonl"
    fly = _run(
        [
            py,
            "-m",
            "jaxrov.deploy.run",
            "--sim",
            "--policy",
            str(pol),
            "--time-scale",
            "20",
            "--log",
            str(log),
        ],
        tmp_path,
        300,
    )
    assert "GATE_REACHED" in fly.stdout + fly.stderr
    end = [json.loads(line) for line in log.read_text().splitlines()][-1]
    assert end["kind"] == "end" and end["exit_code"] == 0
