"""Tests of multi-process training (jaxrov.distributed, the --distributed run in jaxrov.train)
and of the local launcher (jaxrov.launch), on this host over loopback only.

One pair of processes (2 x 1 CPU device, gloo over 127.0.0.1) trains a small run, stops it,
resumes it, then starts a second run in which process 1 kills itself; beside it one process
with 2 forced host devices trains the same run straight through. The pair's metrics, final
weights and policy.npz must equal the single process's, the survivor of the kill must exit
with an error that says why within seconds, and the pair's folder must refuse a resume with
one process. Both programs compile once each (``train.cached_trainer``), in parallel.
"""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from jaxrov import distributed, launch, train
from jaxrov.cli import train as cli_train

pytestmark = pytest.mark.slow

CFG = dict(
    num_envs=16,
    num_steps=8,
    total_steps=16 * 8 * 12,
    hidden_sizes=(16,),
    num_minibatches=2,
    update_epochs=2,
    updates_per_chunk=4,
    pool_size=128,
    eval_layouts=20,
    checkpoint_every=1,
    kl_target=0.01,
)
ENV = {"n_obstacles": 4}
HEARTBEAT_S = 5
DEATH_DEADLINE_S = 30  # the survivor must be gone this long after its peer died

PAIR = textwrap.dedent(f"""
    import os, signal, sys
    from jaxrov import distributed
    distributed.init_distributed(cpu_devices=1, heartbeat_timeout_s={HEARTBEAT_S})
    import jax
    from jaxrov import ppo, presets, train
    assert jax.process_count() == 2 and len(jax.devices()) == 2, jax.devices()
    out, doomed = sys.argv[1], sys.argv[2]
    cfg = presets.make_config(**{CFG!r})
    r = train.train(cfg, {ENV!r}, out=out, log=print, stop_after_chunks=1)
    assert r["interrupted"]
    r = train.train(cfg, {ENV!r}, resume=out, log=print)
    assert not r["interrupted"]
    if jax.process_index() == 0:
        import numpy as np
        np.savez(os.path.join(out, "final_params.npz"),
                 *jax.tree_util.tree_leaves(r["state"].params))
    print("PAIR DONE", flush=True)

    def die_after_first_chunk(env_steps, metrics):
        if jax.process_index() == 1:
            print("KILLING MYSELF", flush=True)
            os.kill(os.getpid(), signal.SIGKILL)

    import dataclasses
    try:
        train.train(dataclasses.replace(cfg, seed=1), {ENV!r}, out=doomed, log=print,
                    progress_fn=die_after_first_chunk)
    except distributed.PeerLost as e:
        distributed.exit_now(str(e))
    print("NOT REACHED: the run went on without its peer", flush=True)
""")

SINGLE = textwrap.dedent(f"""
    import os, sys, jax
    from jaxrov import ppo, presets, train
    assert jax.process_count() == 1 and len(jax.devices()) == 2
    out = sys.argv[1]
    r = train.train(presets.make_config(**{CFG!r}), {ENV!r}, out=out, log=print)
    import numpy as np
    np.savez(os.path.join(out, "final_params.npz"),
             *jax.tree_util.tree_leaves(r["state"].params))
    print("SINGLE DONE", flush=True)
""")


def _env(**extra):
    env = {k: v for k, v in os.environ.items() if k not in distributed.DIST_ENV}
    env.pop("XLA_FLAGS", None)
    return {**env, "JAX_PLATFORMS": "cpu", "PYTHONUNBUFFERED": "1", **extra}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("dist")
    pair_out, doomed, single_out = (str(root / n) for n in ("pair", "doomed", "single"))
    coordinator = f"127.0.0.1:{launch.free_port()}"
    logs = {n: open(root / f"{n}.log", "w+") for n in ("p0", "p1", "single")}
    pair = [
        subprocess.Popen(
            [sys.executable, "-c", PAIR, pair_out, doomed],
            env=launch.process_env(i, 2, coordinator, _env()),
            stdout=logs[f"p{i}"],
            stderr=subprocess.STDOUT,
        )
        for i in range(2)
    ]
    single = subprocess.Popen(
        [sys.executable, "-c", SINGLE, single_out],
        env=_env(XLA_FLAGS="--xla_force_host_platform_device_count=2"),
        stdout=logs["single"],
        stderr=subprocess.STDOUT,
    )
    t_dead = t_survivor = None
    deadline = time.monotonic() + 900
    while time.monotonic() < deadline and any(p.poll() is None for p in (*pair, single)):
        now = time.monotonic()
        if t_dead is None and pair[1].poll() is not None:
            t_dead = now
        if t_survivor is None and pair[0].poll() is not None:
            t_survivor = now
        if t_dead is not None and t_survivor is None and now - t_dead > DEATH_DEADLINE_S:
            pair[0].kill()  # it failed to notice its dead peer; the test says so
        time.sleep(0.1)
    now = time.monotonic()  # both may have ended within the last sleep
    t_dead = now if t_dead is None and pair[1].poll() is not None else t_dead
    t_survivor = now if t_survivor is None and pair[0].poll() is not None else t_survivor
    for p in (*pair, single):
        if p.poll() is None:
            p.kill()
            p.wait()
    text = {}
    for n, f in logs.items():
        f.seek(0)
        text[n] = f.read()
        f.close()
    return dict(
        pair_out=pair_out,
        single_out=single_out,
        doomed=doomed,
        codes=[p.returncode for p in pair],
        single_code=single.returncode,
        survivor_s=None if None in (t_dead, t_survivor) else max(0.0, t_survivor - t_dead),
        text=text,
    )


def _rows(out):
    return [{k: v for k, v in r.items() if k != "steps_per_s"} for r in train.read_metrics(out)]


def test_two_processes_equal_one_process_with_two_devices_through_stop_and_resume(runs):
    t = runs["text"]
    assert "SINGLE DONE" in t["single"], t["single"][-3000:]
    assert "PAIR DONE" in t["p0"] and "PAIR DONE" in t["p1"], t["p0"][-3000:] + t["p1"][-3000:]
    assert "resumed" in t["p0"] and "resumed" not in t["p1"]  # only process 0 logs
    a, b = _rows(runs["pair_out"]), _rows(runs["single_out"])
    n_updates = CFG["total_steps"] // (CFG["num_envs"] * CFG["num_steps"])
    assert len(a) == len(b) == n_updates
    for ra, rb in zip(a, b, strict=True):
        assert ra.keys() == rb.keys()
        for k in ra:
            if ra[k] is None or rb[k] is None:
                assert ra[k] == rb[k], k
            else:
                assert ra[k] == pytest.approx(rb[k], rel=1e-5, abs=1e-6), (k, ra["update"])
    fa = np.load(os.path.join(runs["pair_out"], "final_params.npz"))
    fb = np.load(os.path.join(runs["single_out"], "final_params.npz"))
    assert len(fa.files) == len(fb.files) > 0
    for k in fa.files:
        np.testing.assert_allclose(fa[k], fb[k], rtol=1e-5, atol=1e-6)
    pa = np.load(os.path.join(runs["pair_out"], "policy.npz"))
    pb = np.load(os.path.join(runs["single_out"], "policy.npz"))
    for k in pa.files:
        if pa[k].dtype.kind == "f":
            np.testing.assert_allclose(pa[k], pb[k], rtol=1e-5, atol=1e-6)
    conf = json.load(open(os.path.join(runs["pair_out"], "config.json")))
    assert conf["processes"] == 2 and len(conf["devices"]) == 2
    summ = json.load(open(os.path.join(runs["pair_out"], "summary.json")))
    assert summ["greedy_eval"][0]["episodes"] == CFG["eval_layouts"]


def test_a_dead_process_stops_the_other_with_a_clear_error(runs):
    t = runs["text"]
    assert "KILLING MYSELF" in t["p1"], t["p1"][-3000:]
    assert runs["codes"][1] == -signal.SIGKILL
    assert "NOT REACHED" not in t["p0"]
    assert runs["survivor_s"] is not None, "the surviving process did not exit"
    assert runs["survivor_s"] < DEATH_DEADLINE_S
    # Our message when the collective in flight fails; JAX's own (an abort) when its
    # heartbeat check fires first.
    ours = "another process of this run died" in t["p0"]
    assert (ours and runs["codes"][0] == distributed.EXIT_PEER_LOST) or (
        "another task died" in t["p0"] and runs["codes"][0] != 0
    ), (runs["codes"], t["p0"][-3000:])


def test_resume_with_another_process_count_is_refused(runs, capsys):
    before = open(os.path.join(runs["pair_out"], "metrics.jsonl")).read()
    with pytest.raises(SystemExit) as e:
        cli_train.main(["--resume", runs["pair_out"], "--total-steps", str(CFG["total_steps"] * 2)])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "trained by 2 process(es), this one has 1" in err
    assert "python -m jaxrov.launch -n 2" in err
    with pytest.raises(train.ResumeError, match="same number of processes"):
        train.check_resume_processes(runs["pair_out"])
    train.check_resume_processes(runs["single_out"])  # 1 process wrote it: fine
    assert open(os.path.join(runs["pair_out"], "metrics.jsonl")).read() == before


# ---- the launcher (no JAX in the launched commands) ----------------------------------------
def _launch(code: str, n: int, **kw):
    p = subprocess.run(
        [sys.executable, "-m", "jaxrov.launch", "-n", str(n), *kw.get("opts", []), "--",
         sys.executable, "-c", code],
        capture_output=True, text=True, timeout=60, env=_env(),
    )  # fmt: skip
    return p


def test_launcher_env_prefixes_and_worst_exit_code():
    # SIGTERM ignored (and 5 s for every process to get there): the launcher's stop of the
    # others must not change their statuses.
    code = (
        "import os, signal, sys, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
        "i = int(os.environ['JAX_PROCESS_ID']); time.sleep(5); "
        "print(os.environ['JAX_COORDINATOR_ADDRESS'], os.environ['JAX_NUM_PROCESSES'], i); "
        "print('err', i, file=sys.stderr); sys.exit(3 * i)"
    )
    p = _launch(code, 3)
    assert p.returncode == 6, p.stderr
    lines = sorted(line for line in p.stdout.splitlines() if line.startswith("["))
    assert [line.split()[0] for line in lines] == ["[0]", "[1]", "[2]"]
    addr = {line.split()[1] for line in lines}
    assert len(addr) == 1 and addr.pop().startswith("127.0.0.1:")
    assert all(line.split()[2:] == ["3", line[1]] for line in lines)
    assert "[2] err 2" in p.stderr and "exit statuses" in p.stderr


def test_launcher_stops_the_others_when_one_fails():
    code = (
        "import os, sys, time\n"
        "if os.environ['JAX_PROCESS_ID'] == '1': sys.exit(4)\n"
        "time.sleep(120)\n"
    )
    t0 = time.monotonic()
    p = _launch(code, 2, opts=["--grace", "2"])
    assert time.monotonic() - t0 < 30
    # The cause's status, not the SIGTERM the launcher sent the sleeper (143).
    assert p.returncode == 4, p.stderr
    assert "process 1 failed (exit status 4); stopping the others" in p.stderr
    assert "[0] 143" in p.stderr


def test_launcher_usage_errors():
    p = subprocess.run([sys.executable, "-m", "jaxrov.launch", "-n", "2"], capture_output=True,
                       text=True, timeout=30, env=_env())  # fmt: skip
    assert p.returncode == 2 and "no command after '--'" in p.stderr
    assert launch.exit_code(-9) == 137 and launch.exit_code(3) == 3
    env = launch.process_env(1, 2, "127.0.0.1:5", {}, one_device_each=True)
    assert env["JAX_LOCAL_DEVICE_IDS"] == "1" and env["JAX_PROCESS_ID"] == "1"
    assert "JAX_LOCAL_DEVICE_IDS" not in launch.process_env(1, 2, "127.0.0.1:5", {})


def test_init_distributed_rejects_bad_settings(monkeypatch):
    monkeypatch.setenv("JAX_NUM_PROCESSES", "two")
    with pytest.raises(ValueError, match="JAX_NUM_PROCESSES='two'"):
        distributed.init_distributed()
    monkeypatch.delenv("JAX_NUM_PROCESSES")
    with pytest.raises(ValueError, match=r"process id 2 is not in \[0, 2\)"):
        distributed.init_distributed("127.0.0.1:1234", 2, 2)
    with pytest.raises(ValueError, match="expected HOST:PORT"):
        distributed.init_distributed("localhost", 2, 0)


def test_seeds_split_across_device_groups_equal_the_vmapped_seeds():
    """member_shards 2: each device (a process, in a multi-process run) trains its own half
    of the seeds; the seeds' metrics and weights are those of all seeds on one device."""
    code = textwrap.dedent("""
        import jax, numpy as np
        from jaxrov import env as env_mod, ppo, presets
        devs = jax.devices()
        assert len(devs) == 2
        env = env_mod.CorridorEnv(env_mod.task.CorridorConfig(n_obstacles=4), pool_size=128)

        def run(devices, **kw):
            cfg = presets.make_config(num_envs=8, num_steps=8, total_steps=128, hidden_sizes=(16,),
                                  num_minibatches=2, update_epochs=2, updates_per_chunk=2,
                                  num_seeds=2, **kw)
            tr = ppo.make_train(cfg, env, env.default_params, devices)
            ts, m = tr.run_chunk(tr.init(jax.random.PRNGKey(0)), 2)
            return ts, m

        ts, m = run(devs, member_shards=2)
        leaf = jax.tree_util.tree_leaves(ts.params)[0]
        assert [s.data.shape[0] for s in leaf.addressable_shards] == [1, 1]  # a seed each
        assert m["policy_loss"].shape == (2, 2)
        ref_ts, ref_m = run(devs[:1])
        for k in m:
            np.testing.assert_allclose(m[k], ref_m[k], rtol=2e-4, atol=2e-6, err_msg=k)
        for x, y in zip(jax.tree_util.tree_leaves(jax.device_get(ts.params)),
                        jax.tree_util.tree_leaves(jax.device_get(ref_ts.params))):
            np.testing.assert_allclose(x, y, rtol=2e-4, atol=2e-6)
        for bad in (dict(num_seeds=3, member_shards=2), dict(member_shards=3)):
            try:
                presets.make_config(num_envs=8, **bad).validate(2)
                raise SystemExit(f"accepted {bad}")
            except ValueError as e:
                assert "member_shards" in str(e), e
        print("OK")
    """)
    p = subprocess.run(
        [sys.executable, "-c", code],
        env=_env(XLA_FLAGS="--xla_force_host_platform_device_count=2"),
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert p.returncode == 0 and "OK" in p.stdout, p.stderr[-3000:]
