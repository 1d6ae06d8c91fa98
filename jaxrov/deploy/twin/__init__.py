"""The live digital twin: supervise a mission from a browser, its simulated twin beside it.

``python -m jaxrov.deploy.run ... --twin [HOST:]PORT`` serves a page (bound to 127.0.0.1
unless a host is given) that follows the mission live; ``python -m jaxrov.deploy.twin
replay mission.jsonl`` plays a finished mission on the same page with a time slider.

* :mod:`~jaxrov.deploy.twin.model`: records -> what the page shows; the twin's prediction
  (the same policy under the same rules, :mod:`jaxrov.numpy_env`, from the vehicle's
  current state, refreshed at each decision) and the divergence alarm. NumPy only.
* :mod:`~jaxrov.deploy.twin.server`: :class:`TwinServer` (Starlette + uvicorn in its own
  thread; ``publish(record)`` is all the control loop calls) and :class:`ReplaySource`.
* ``static/``: the page (HTML, JS, CSS; no CDN, no web font: it works offline).

The web stack is the optional extra ``pip install "jaxrov[twin]"``; it is imported only when
a server is started, so the bare loop stays light.
"""

from __future__ import annotations

from jaxrov.deploy.twin.model import TwinModel, divergence_m, predict_path

__all__ = ["TwinModel", "divergence_m", "predict_path", "check_web_stack", "start_twin"]


def check_web_stack() -> None:
    """Raise ``ImportError`` saying what to install if the twin's web stack is missing."""
    missing = []
    for mod in ("starlette", "uvicorn", "websockets"):
        try:
            __import__(mod)
        except ImportError:
            missing.append(mod)
    if missing:
        raise ImportError(
            f'the twin needs {", ".join(missing)} (not installed): pip install "jaxrov[twin]"'
        )


def start_twin(spec: str, policy=None, divergence_m: float = 0.5, **kw):
    """Parse ``[HOST:]PORT``, check the web stack, start and return a
    :class:`~jaxrov.deploy.twin.server.TwinServer` (raises ``ValueError`` for a bad spec,
    ``ImportError`` for a missing stack, ``OSError`` if the address cannot be bound)."""
    from jaxrov.deploy.twin.server import TwinServer, parse_host_port

    host, port = parse_host_port(spec)
    check_web_stack()
    return TwinServer(host, port, policy=policy, divergence_m=divergence_m, **kw).start()
