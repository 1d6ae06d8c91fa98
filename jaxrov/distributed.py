"""Several processes, one run: JAX's multi-controller runtime (``jax.distributed``).

Every process runs the same program (``python -m jaxrov.ppo --distributed ...``) on its own
devices; ``jax.devices()`` then lists every process's devices, and the trainer's mesh
(:func:`jaxrov.mesh.shard_run`) spans them, so the update's all-reduces cross processes
(gloo over TCP on CPUs, NCCL on GPUs) and nothing else in the algorithm changes. This module
holds what the *run* needs on top of that (:mod:`jaxrov.train` calls it):

* :func:`init_distributed`: join the runtime, from flags, :data:`DIST_ENV`, or SLURM / Open
  MPI detection, with a heartbeat timeout after which a dead peer stops the others;
* :func:`broadcast_text`, :func:`agree_max`: the few host-side decisions every process must
  take alike (the run folder's name, whether to stop after this chunk);
* :class:`StopRequest`: Ctrl-C / SIGTERM as a flag that the processes agree on after a chunk,
  so that they all stop (and checkpoint) at the same update;
* :func:`host_copy`: a global state as NumPy on every process (for export and evaluation);
* :class:`PeerLost` / :func:`peer_lost_message`: a collective that failed because another
  process died, turned into an error a user can act on.

With one process every helper is the identity (or a local computation), so a one-process run
takes the very code path it took before.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys

import jax
import numpy as np

#: Environment variables read when the flags are not given (``jax.distributed`` itself reads
#: ``JAX_COORDINATOR_ADDRESS``; the other two are ours, named alike). :mod:`jaxrov.launch`
#: sets all three; on SLURM or Open MPI leave them unset and JAX reads the scheduler's own.
DIST_ENV = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")

#: Exit status of a process whose peer died (the launcher reports it as such).
EXIT_PEER_LOST = 75


class PeerLost(RuntimeError):
    """A cross-process collective failed: another process of the run died or hung."""


def _env_int(name: str) -> int | None:
    v = os.environ.get(name)
    if v in (None, ""):
        return None
    try:
        return int(v)
    except ValueError:
        raise ValueError(f"environment variable {name}={v!r}: expected an integer") from None


def init_distributed(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    cpu_devices: int | None = None,
    heartbeat_timeout_s: int = 10,
    init_timeout_s: int = 300,
) -> None:
    """Join the multi-controller runtime (``jax.distributed.initialize``); call it before
    JAX's first computation. Arguments left ``None`` come from :data:`DIST_ENV`; what is
    still unset is left to JAX's cluster detection (SLURM, Open MPI). CPU collectives go
    through gloo (TCP); GPU ones through NCCL. A process whose heartbeats stop for
    ``heartbeat_timeout_s`` is declared dead and JAX stops the others (a collective in
    flight usually fails sooner: :class:`PeerLost`). ``cpu_devices``: this process's
    XLA:CPU devices (as :func:`jaxrov.devices.use_cpu_devices`, which cannot be used here:
    it starts the backends). Afterwards ``jax.process_index()``, ``jax.process_count()``
    and ``jax.devices()`` (every process's) tell the result."""
    coordinator = coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS") or None
    if num_processes is None:
        num_processes = _env_int("JAX_NUM_PROCESSES")
    if process_id is None:
        process_id = _env_int("JAX_PROCESS_ID")
    if num_processes is not None and num_processes < 1:
        raise ValueError(f"the number of processes must be >= 1, got {num_processes}")
    if process_id is not None and num_processes is not None and not 0 <= process_id < num_processes:
        raise ValueError(f"process id {process_id} is not in [0, {num_processes})")
    if coordinator is not None and ":" not in coordinator:
        raise ValueError(f"coordinator address {coordinator!r}: expected HOST:PORT")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    if cpu_devices is not None:
        jax.config.update("jax_num_cpu_devices", cpu_devices)
    try:
        jax.distributed.initialize(
            coordinator,
            num_processes,
            process_id,
            initialization_timeout=init_timeout_s,
            heartbeat_timeout_seconds=heartbeat_timeout_s,
        )
    except ValueError as e:  # JAX: "coordinator_address should be defined." and the like
        raise ValueError(
            f"--distributed: {e} Give --coordinator HOST:PORT, --num-processes N and "
            f"--process-id I (or set {', '.join(DIST_ENV)}), run under SLURM or Open MPI, "
            "or start the processes with python -m jaxrov.launch -n N -- ..."
        ) from e


@contextlib.contextmanager
def _peer_check():
    """A failed collective (JAX raises ``JaxRuntimeError``, or ``ValueError`` from
    ``multihost_utils``: "Gloo AllGather failed ... Connection reset by peer") as
    :class:`PeerLost`."""
    try:
        yield
    except (jax.errors.JaxRuntimeError, ValueError) as e:
        if "gloo" in str(e).lower() or isinstance(e, jax.errors.JaxRuntimeError):
            raise PeerLost(peer_lost_message(e, None)) from e
        raise


def is_primary() -> bool:
    """Whether this process writes the run's files and logs (process 0)."""
    return jax.process_index() == 0


def broadcast_text(text: str, max_bytes: int = 4096) -> str:
    """Process 0's ``text`` on every process (identity with one process)."""
    if jax.process_count() == 1:
        return text
    from jax.experimental import multihost_utils

    raw = text.encode()[:max_bytes] if is_primary() else b""
    buf = np.zeros(max_bytes + 1, np.uint8)  # + 1: a zero terminator always fits
    buf[: len(raw)] = np.frombuffer(raw, np.uint8)
    with _peer_check():
        out = np.asarray(multihost_utils.broadcast_one_to_all(buf))
    return bytes(out[: int(np.argmin(out))]).decode()


def agree_max(value: int) -> int:
    """The largest of every process's ``value`` (identity with one process)."""
    if jax.process_count() == 1:
        return int(value)
    from jax.experimental import multihost_utils

    with _peer_check():
        return int(np.max(multihost_utils.process_allgather(np.int32(value))))


def host_copy(tree):
    """``tree``'s arrays as NumPy on every process, whole even where they are sharded
    across processes (a collective: every process must call it)."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    with _peer_check():
        return multihost_utils.process_allgather(tree, tiled=True)


class StopRequest:
    """SIGINT / SIGTERM as a flag while the run is in its loop (several processes only).

    A process stopped by Ctrl-C in the middle of a collective would leave the others
    waiting, and processes that stop at different updates cannot write one checkpoint.
    So the signal only sets a flag; after each chunk the processes agree (:func:`agree_max`)
    and, if any was asked, all save the same update and stop. SLURM's SIGTERM before a
    time limit takes the same path."""

    def __init__(self):
        self.requested = False
        self._old = {}

    def _handler(self, signum, frame):
        if self.requested:  # a second Ctrl-C: the user means it
            raise KeyboardInterrupt
        self.requested = True
        print(
            f"process {jax.process_index()}: {signal.Signals(signum).name}: stopping after "
            "this chunk (with a checkpoint); again to abort",
            file=sys.stderr,
            flush=True,
        )

    def __enter__(self):
        for s in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[s] = signal.signal(s, self._handler)
            except ValueError:  # not the main thread: leave signals alone
                pass
        return self

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)
        return False

    def agreed(self) -> bool:
        return bool(agree_max(int(self.requested)))


def peer_lost_message(err: BaseException, run_dir: str | None) -> str:
    """What to tell the user when a collective failed in a multi-process run."""
    first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
    resume = f" --resume {run_dir}" if run_dir else ""
    return (
        f"process {jax.process_index()} of {jax.process_count()}: a cross-process collective "
        f"failed, most likely because another process of this run died or was killed (see its "
        f"output above). Stopping this process too; the run can continue from its last "
        f"checkpoint with the same number of processes ({jax.process_count()}) and{resume}. "
        f"JAX said: {first}"
    )


def exit_now(message: str, status: int = EXIT_PEER_LOST) -> None:
    """Print ``message`` and leave at once with ``status``: a normal exit would wait in
    ``jax.distributed``'s shutdown barrier for the other processes (a dead one never
    comes), then abort with a C++ stack trace."""
    print(message, file=sys.stderr, flush=True)
    sys.stdout.flush()
    os._exit(status)
