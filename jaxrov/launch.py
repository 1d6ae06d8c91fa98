"""Start a multi-process JAX run on this host: ``python -m jaxrov.launch -n N -- COMMAND...``.

The launcher picks a free TCP port for the coordinator (process 0's coordination service on
``--host``, default 127.0.0.1), starts ``N`` copies of ``COMMAND`` with

    JAX_COORDINATOR_ADDRESS=HOST:PORT  JAX_NUM_PROCESSES=N  JAX_PROCESS_ID=i

(the variables :func:`jaxrov.distributed.init_distributed` reads; ``PYTHONUNBUFFERED=1`` so
that lines arrive as they are printed), and streams every line of their output prefixed
with ``[i]`` (stdout to stdout, stderr to stderr). Ctrl-C and SIGTERM are forwarded to every
process (the trainer then saves a checkpoint at the same update on all of them and stops);
when one process fails, the others get SIGTERM, then SIGKILL after ``--grace`` seconds. The
launcher's exit status is the worst of the processes' (a signal ``s`` counts as ``128 + s``),
leaving out those it stopped itself because another had failed (their SIGTERM is not the
cause).

    python -m jaxrov.launch -n 2 -- python -m jaxrov.ppo --distributed --num-envs 2048

It is for one host (several GPUs of a node, or CPU processes); on a cluster the scheduler
starts the processes (``srun``), and JAX reads SLURM's variables itself.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on ``host`` that nothing listens on now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def process_env(
    i: int, n: int, coordinator: str, base: dict | None = None, one_device_each: bool = False
) -> dict:
    """The environment of process ``i`` of ``n``. ``one_device_each``: process ``i`` uses
    accelerator ``i`` only (``JAX_LOCAL_DEVICE_IDS``, read by ``jax.distributed``), the
    usual layout for N GPUs of one node."""
    env = dict(os.environ if base is None else base)
    env.update(
        JAX_COORDINATOR_ADDRESS=coordinator,
        JAX_NUM_PROCESSES=str(n),
        JAX_PROCESS_ID=str(i),
        PYTHONUNBUFFERED="1",
    )
    if one_device_each:
        env["JAX_LOCAL_DEVICE_IDS"] = str(i)
    return env


def exit_code(returncode: int) -> int:
    """A ``Popen.returncode`` as a shell exit status (killed by signal s: 128 + s)."""
    return 128 - returncode if returncode < 0 else returncode


def _pump(stream, out, prefix: str, lock: threading.Lock):
    for line in iter(stream.readline, ""):
        with lock:
            out.write(prefix + line if line.endswith("\n") else prefix + line + "\n")
            out.flush()
    stream.close()


def _describe(returncode: int) -> str:
    if returncode < 0:
        try:
            return f"killed by {signal.Signals(-returncode).name}"
        except ValueError:
            return f"killed by signal {-returncode}"
    return f"exit status {returncode}"


def launch(
    command: Sequence[str],
    n: int,
    host: str = "127.0.0.1",
    port: int | None = None,
    grace_s: float = 10.0,
    one_device_each: bool = False,
    stdout=None,
    stderr=None,
) -> int:
    """Run ``n`` copies of ``command`` as one multi-process job; returns the worst exit
    status. See the module docstring."""
    if n < 1:
        raise ValueError(f"-n must be >= 1, got {n}")
    if not command:
        raise ValueError("no command given: python -m jaxrov.launch -n N -- COMMAND ...")
    stdout, stderr = stdout or sys.stdout, stderr or sys.stderr
    coordinator = f"{host}:{port or free_port(host)}"
    lock = threading.Lock()

    def say(msg):
        with lock:
            stderr.write(f"[launch] {msg}\n")
            stderr.flush()

    procs, pumps, stopped = [], [], set()
    for i in range(n):
        # Each process in its own session: a terminal's Ctrl-C reaches the launcher only,
        # which forwards it once to every process (a second one would abort them).
        p = subprocess.Popen(
            list(command),
            env=process_env(i, n, coordinator, one_device_each=one_device_each),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            bufsize=1,
            start_new_session=True,
        )
        procs.append(p)
        width = len(str(n - 1))
        for stream, out in ((p.stdout, stdout), (p.stderr, stderr)):
            t = threading.Thread(target=_pump, args=(stream, out, f"[{i:>{width}}] ", lock))
            t.daemon = True
            t.start()
            pumps.append(t)
    say(f"{n} process(es), coordinator {coordinator}: {' '.join(command)}")

    def signal_all(sig):
        for p in procs:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, sig)
                except ProcessLookupError:
                    pass

    def forward(signum, frame):
        say(f"{signal.Signals(signum).name}: forwarded to every process")
        signal_all(signum)

    old = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        kill_at = None
        while True:
            codes = [p.poll() for p in procs]
            if all(c is not None for c in codes):
                break
            failed = [i for i, c in enumerate(codes) if c not in (None, 0)]
            if failed and kill_at is None:
                i = failed[0]
                say(f"process {i} failed ({_describe(codes[i])}); stopping the others")
                stopped.update(j for j, c in enumerate(codes) if c is None)
                signal_all(signal.SIGTERM)
                kill_at = time.monotonic() + grace_s
            if kill_at is not None and time.monotonic() > kill_at:
                say(f"processes still running {grace_s:g} s after SIGTERM: SIGKILL")
                signal_all(signal.SIGKILL)
                kill_at = float("inf")
            time.sleep(0.05)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        signal_all(signal.SIGKILL)  # only if the launcher itself is failing
        for t in pumps:
            t.join(timeout=5)
    statuses = [exit_code(p.returncode) for p in procs]
    if any(statuses):
        say("exit statuses: " + ", ".join(f"[{i}] {c}" for i, c in enumerate(statuses)))
    # a process the launcher stopped counts unless it died of that stop (SIGTERM / SIGKILL)
    ours = (128 + signal.SIGTERM, 128 + signal.SIGKILL)
    causes = [c for i, c in enumerate(statuses) if i not in stopped or c not in ours]
    return max(causes or statuses)


if __name__ == "__main__":  # python -m jaxrov.launch: the command, jaxrov.cli.launch
    import runpy

    runpy.run_module("jaxrov.cli.launch", run_name="__main__", alter_sys=True)
