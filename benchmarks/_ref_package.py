"""The ``jaxrov`` package of a git ref, importable beside this checkout as ``jaxrov_ref``.

For A/B benchmarks that time two versions alternately in one process (on a shared machine,
separate processes mostly measure the load of the moment): ``git archive REF jaxrov`` is
extracted under a temporary folder, every ``from jaxrov`` / ``import jaxrov`` is rewritten to
``jaxrov_ref``, and the package's ``__init__`` is left empty (its registrations and
re-exports would clash with this checkout's).
"""

from __future__ import annotations

import importlib
import io
import os
import re
import subprocess
import sys
import tarfile

_IMPORT = re.compile(r"\b(from|import) jaxrov\b")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def load_ref_module(ref: str, module: str, into: str):
    """``jaxrov_ref.<module>`` of git ref ``ref``, its package extracted under ``into``."""
    try:
        tar = subprocess.run(
            ["git", "-C", ROOT, "archive", ref, "jaxrov"], check=True, capture_output=True
        ).stdout
    except subprocess.CalledProcessError as e:
        raise SystemExit(f"cannot read jaxrov/ at {ref!r}: {e.stderr.decode().strip()}") from None
    top = os.path.join(into, "jaxrov_ref")
    with tarfile.open(fileobj=io.BytesIO(tar)) as archive:
        for member in archive.getmembers():
            if not member.isfile():
                continue
            path = os.path.join(top, os.path.relpath(member.name, "jaxrov"))
            os.makedirs(os.path.dirname(path), exist_ok=True)
            data = archive.extractfile(member).read()
            if path == os.path.join(top, "__init__.py"):
                data = b""
            elif path.endswith(".py"):
                data = _IMPORT.sub(r"\1 jaxrov_ref", data.decode()).encode()
            with open(path, "wb") as f:
                f.write(data)
    sys.path.insert(0, into)
    return importlib.import_module(f"jaxrov_ref.{module}")
