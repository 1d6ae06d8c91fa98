"""The notebooks run, top to bottom, at the small scale (``JAXROV_NB_SCALE=ci``).

Each notebook is executed with nbclient in a fresh kernel of *this* interpreter (the
ipykernel that is installed next to jupyter_client, whatever kernelspecs the machine has),
in a temporary working directory. The test fails on any cell error (the notebooks assert
their own invariants too), on committed outputs, and when a figure or table that the
notebook promises is missing.
"""

import os
import pathlib
import re

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

from jupyter_client.kernelspec import KernelSpecManager  # noqa: E402 (after importorskip)
from jupyter_client.manager import KernelManager  # noqa: E402

pytestmark = pytest.mark.slow

NB_DIR = pathlib.Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = ("quickstart.ipynb", "seeds_and_sweeps.ipynb")


def _kernel_manager() -> KernelManager:
    # kernel_dirs=[]: ignore installed kernelspecs (a user-wide "python3" may point at
    # another Python); jupyter_client then uses ipykernel's own spec, i.e. sys.executable.
    ksm = KernelSpecManager(kernel_dirs=[])
    return KernelManager(kernel_name="python3", kernel_spec_manager=ksm)


@pytest.fixture(scope="module")
def jax_cache(tmp_path_factory):
    """One persistent compilation cache for both notebooks of this run: programs they share
    (the reset pool, the evaluation layouts) compile once. Fresh per test session."""
    return tmp_path_factory.mktemp("jax_cache")


def _execute(name: str, workdir: pathlib.Path, monkeypatch, cache: pathlib.Path):
    nb = nbformat.read(NB_DIR / name, as_version=4)
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(cache))
    monkeypatch.setenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
    monkeypatch.setenv("JAXROV_NB_SCALE", "ci")
    monkeypatch.setenv("JAXROV_NB_OUT", str(workdir))
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    client = nbclient.NotebookClient(
        nb, km=_kernel_manager(), timeout=240, resources={"metadata": {"path": str(workdir)}}
    )
    client.execute()
    return nb


def _text(nb) -> str:
    out = []
    for cell in nb.cells:
        for o in cell.get("outputs", []):
            if "text" in o:
                out.append(o["text"])
            for mime in ("text/plain", "text/markdown"):
                if mime in o.get("data", {}):
                    out.append(o["data"][mime])
    return "\n".join(out)


def _images(nb, mime: str = "image/png") -> int:
    return sum(mime in o.get("data", {}) for c in nb.cells for o in c.get("outputs", []))


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_committed_without_outputs(name):
    nb = nbformat.read(NB_DIR / name, as_version=4)
    nbformat.validate(nb)
    for i, cell in enumerate(nb.cells):
        if cell.cell_type == "code":
            assert not cell.outputs, f"{name} cell {i} has committed outputs"
            assert cell.execution_count is None, f"{name} cell {i} has an execution count"


def test_quickstart(tmp_path, monkeypatch, jax_cache):
    nb = _execute("quickstart.ipynb", tmp_path, monkeypatch, jax_cache)
    text = _text(nb)
    assert "scale 'ci'" in text
    # The comparison table, one row per controller, and the per-method outcome lines.
    assert re.search(r"^\| PPO \| [\d.]+ \[", text, flags=re.M)
    assert re.search(r"^\| DWA \(paper form\) \| [\d.]+ \[", text, flags=re.M)
    assert re.search(r"PPO: success [\d.]+%, collision", text)
    assert _images(nb) >= 4  # layout + observation, vector, curves, trajectories
    assert _images(nb, "image/gif") == 1  # the animated episode, displayed
    gif = tmp_path / "quickstart_episode.gif"
    assert gif.exists() and gif.stat().st_size > 1000
    assert os.path.exists(tmp_path / "policy.npz")


def test_seeds_and_sweeps(tmp_path, monkeypatch, jax_cache):
    nb = _execute("seeds_and_sweeps.ipynb", tmp_path, monkeypatch, jax_cache)
    text = _text(nb)
    assert "scale 'ci'" in text
    # Three seeds trained in one program, then each evaluated: a table row per seed.
    assert re.search(r"3 seeds x 32 envs", text)
    rows = re.findall(
        r"^\s+(\d+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)\s+(-?[\d.]+)$", text, flags=re.M
    )
    assert [int(r[0]) for r in rows] == [0, 1, 2]
    for r in rows:
        assert abs(sum(float(v) for v in r[1:5]) - 1.0) < 1e-2
    # The grid: 2 x 2 points x 2 seeds in one program, a held-out row per grid point.
    assert "4 grid points x 2 seeds = 8 members in one program" in text
    points = re.findall(
        r"^lr=([\d.e-]+) ent_coef=([\d.e-]+)\s+([\d.]+) ± ([\d.]+)", text, flags=re.M
    )
    assert [(float(a), float(b)) for a, b, _, _ in points] == [
        (1e-3, 0.0),
        (1e-3, 0.01),
        (3e-3, 0.0),
        (3e-3, 0.01),
    ]
    assert re.search(r"best member: \d", text)
    assert _images(nb) >= 3  # the spread of the curves, the per-seed outcomes, the grid
