"""Tests of jaxrov.sweep and the traced hyperparameters (jaxrov.hparams.HParams): parsing and its
errors, the grid and member bookkeeping, the best-member rule, and runs: a sweep of one point
is the plain run bit for bit, a grid member is the plain run of its point, the run folder,
stop/resume of a grid, and a bound of 0 under compiled-in clipping (unclipped)."""

import dataclasses
import json
import os

import jax
import numpy as np
import pytest

from jaxrov import env as env_mod
from jaxrov import export, hparams, ppo, presets, sweep, train
from jaxrov.cli import train as cli_train

# Small enough for seconds per run once compiled; the adaptive KL penalty is on so that it
# is exercised under the grid too. The runs below share compilations by member count.
SMALL = dict(
    num_envs=64,
    num_steps=16,
    total_steps=64 * 16 * 20,
    hidden_sizes=(32, 32),
    pool_size=512,
    updates_per_chunk=5,
    checkpoint_every=2,
    eval_layouts=20,
    lr=2e-3,
    kl_target=0.01,
    num_seeds=2,
)
ENV = {"n_obstacles": 4}
GRID = {"lr": (1e-3, 3e-3), "ent_coef": (0.0, 0.01)}
MEMBER_ONLY = ("steps_per_s", *sweep.MEMBER_KEYS)


def quiet(_):
    pass


def _rows(out):
    return [
        {k: v for k, v in r.items() if k not in MEMBER_ONLY and not k.startswith(sweep.HP_PREFIX)}
        for r in train.read_metrics(out)
    ]


def _leaves_equal(a, b):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


# ---- parsing and bookkeeping -------------------------------------------------------------
def test_parse_sweep_and_its_errors():
    assert sweep.parse_sweep(["lr=3e-4,1e-3", "ent-coef=0,0.01"]) == {
        "lr": (3e-4, 1e-3),
        "ent_coef": (0.0, 0.01),
    }
    cases = [
        (["lr"], "expects NAME=V1,V2"),
        (["lr="], "expects NAME=V1,V2"),
        (["learning_rate=1"], "unknown PPO option 'learning_rate'"),
        (["num_envs=64,128"], "num_envs cannot vary within one program"),
        (["anneal_lr=0,1"], "anneal_lr cannot vary"),
        (["lr=1e-3", "lr=2e-3"], "given twice"),
        (["lr=1e-3,fast"], "'fast' is not a number"),
        (["lr=1e-3,nan"], "not a finite number"),
        (["gamma=0.9,0.9"], "repeated value"),
    ]
    for specs, msg in cases:
        with pytest.raises(ValueError, match=msg):
            sweep.parse_sweep(specs)


def test_grid_members_and_checks():
    pts = sweep.grid_points(GRID)
    assert pts == [
        {"lr": 1e-3, "ent_coef": 0.0},
        {"lr": 1e-3, "ent_coef": 0.01},
        {"lr": 3e-3, "ent_coef": 0.0},
        {"lr": 3e-3, "ent_coef": 0.01},
    ]  # the first flag outermost
    cfg = presets.make_config(**{**SMALL, "num_seeds": 3, "seed": 5})
    mem = sweep.Members(cfg, GRID)
    assert mem.count == 12 and mem.header() == ("member", "point", "hp_lr", "hp_ent_coef")
    assert mem.fields(7) == {"seed": 6, "member": 7, "point": 2, "hp_lr": 3e-3, "hp_ent_coef": 0.0}
    plain = sweep.Members(cfg, {})
    assert plain.count == 3 and plain.header() == () and plain.fields(2) == {"seed": 7}
    # Values are checked as PPOConfig values, before JAX compiles anything.
    with pytest.raises(ValueError, match=r"grid point 1 .*gamma must lie in \[0, 1\]"):
        sweep.sweep_config(cfg, {"gamma": (0.9, 1.5)})
    with pytest.raises(ValueError, match="cannot vary within one program"):
        hparams.HParams.create(cfg, [{"num_envs": 32}])
    # Clipping is compiled in when a point clips; a configuration without it refuses one.
    assert sweep.sweep_config(cfg, {"max_grad_norm": (0.0, 0.5, 2.0)}).max_grad_norm == 2.0
    unclipped = dataclasses.replace(cfg, max_grad_norm=0.0)
    with pytest.raises(ValueError, match="needs gradient clipping compiled in"):
        hparams.grid_configs(unclipped, [{"max_grad_norm": 0.5}])
    hp = hparams.HParams.create(cfg, pts)
    np.testing.assert_array_equal(hp.lr, np.float32([1e-3, 1e-3, 3e-3, 3e-3]))
    assert hp.gamma.shape == (4,) and float(hp.gamma[0]) == np.float32(cfg.gamma)


def test_best_member_rule():
    ev = [
        {"success": 0.5, "return_mean": 3.0},
        {"success": 0.9, "return_mean": 1.0},
        {"success": 0.9, "return_mean": 2.0},  # ties on success: the higher return
        {"success": 0.9, "return_mean": 2.0},  # a full tie: the lower member index
    ]
    assert sweep.best_member(ev, [1.0, 0.0, 0.0, 0.0]) == 2
    # Not evaluated (interrupted): by final training success; NaN never wins.
    assert sweep.best_member([None] * 3, [0.2, float("nan"), 0.4]) == 2
    assert sweep.best_member([None] * 2, [float("nan"), float("nan")]) == 0


def test_cli_rejects_bad_sweeps_before_compiling(capsys, tmp_path):
    out = str(tmp_path / "x")
    for argv, msg in (
        (["--sweep", "num_envs=64,128"], "cannot vary within one program"),
        (["--sweep", "lr=-1,1e-3"], "lr must be a finite number > 0"),
        (["--sweep", "clip=0.1"], "unknown PPO option 'clip'"),
    ):
        with pytest.raises(SystemExit) as e:
            cli_train.main(["--out", out, *argv])
        assert e.value.code == 2 and msg in capsys.readouterr().err, argv
    assert not os.path.exists(out)


# ---- runs --------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("plain") / "run")
    return out, train.train(presets.make_config(**SMALL), ENV, out=out, log=quiet)


@pytest.mark.slow
def test_sweep_of_one_point_is_the_plain_run(plain, tmp_path):
    a, res_a = plain
    b = str(tmp_path / "one")
    cfg = presets.make_config(**SMALL)
    res_b = train.train(cfg, ENV, out=b, log=quiet, sweep={"lr": (cfg.lr,)})
    assert _rows(b) == _rows(a)  # every metric of every update, to the last bit
    _leaves_equal(res_a["state"], res_b["state"])
    assert res_b["greedy_eval"] == res_a["greedy_eval"]
    assert train.read_metrics(b)[0]["hp_lr"] == cfg.lr


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    """The 2 x 2 grid x 2 seeds through the CLI."""
    out = str(tmp_path_factory.mktemp("grid") / "run")
    argv = ["--out", out, "--env", "n_obstacles=4"]
    for k, v in SMALL.items():
        argv += [
            f"--{k.replace('_', '-')}",
            ",".join(map(str, v)) if isinstance(v, tuple) else str(v),
        ]
    for k, v in GRID.items():
        argv += ["--sweep", f"{k}={','.join(map(str, v))}"]
    return out, cli_train.main(argv)


@pytest.mark.slow
def test_grid_run_folder(grid, capsys):
    out, res = grid
    cfg = presets.make_config(**SMALL)
    conf = json.load(open(os.path.join(out, "config.json")))
    assert conf["sweep"] == {k: list(v) for k, v in GRID.items()}
    rows = train.read_metrics(out)
    assert len(rows) == cfg.num_updates * 8
    assert {(r["member"], r["point"], r["seed"]) for r in rows} == {
        (g * 2 + s, g, s) for g in range(4) for s in range(2)
    }
    for r in rows:
        pt = sweep.grid_points(GRID)[r["point"]]
        assert (r["hp_lr"], r["hp_ent_coef"]) == (pt["lr"], pt["ent_coef"])
    # The annealed rate per member starts at its base learning rate.
    first = [r for r in rows if r["update"] == 0]
    assert [r["lr"] for r in first] == pytest.approx([r["hp_lr"] for r in first], rel=1e-6)
    with open(os.path.join(out, "metrics.csv")) as f:
        head = f.readline().strip().split(",")
    assert head[:8] == [*train.ROW_KEYS, "member", "point", "hp_lr", "hp_ent_coef"]
    with open(os.path.join(out, "sweep_curves.png"), "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    summ = json.load(open(os.path.join(out, "summary.json")))
    assert len(summ["members"]) == 8 and len(summ["points"]) == 4
    # The best member by the rule, recomputed from the summary by brute force.
    key = [
        (m["greedy_eval"]["success"], m["greedy_eval"]["return_mean"], -m["member"])
        for m in summ["members"]
    ]
    best = max(range(8), key=lambda m: key[m])
    assert summ["best"]["member"] == best == res["best"]["member"]
    pol = export.NumpyPolicy.load(os.path.join(out, "policy.npz"))
    assert pol.meta["info"]["member"] == best
    for m in summ["members"]:
        p = export.NumpyPolicy.load(os.path.join(out, m["policy"]))
        assert p.meta["info"]["member"] == m["member"]
        assert p.meta["info"]["hparams"] == summ["points"][m["point"]]["hparams"]
    # Each point's spread is over its own seeds.
    p0 = summ["points"][0]["greedy_success"]
    s0 = [summ["members"][i]["greedy_eval"]["success"] for i in (0, 1)]
    assert p0["mean"] == pytest.approx(np.mean(s0)) and p0["min"] == min(s0)


@pytest.mark.slow
def test_grid_member_is_the_plain_run_of_its_point(grid, plain):
    """Point 2 (lr 3e-3, ent 0) seed s of the grid against the plain run of that point: the
    same initialisation and layouts, and the same update (the batch of 8 members against 2
    may round differently, so the first update is compared closely, not bitwise)."""
    out, _ = grid
    cfg = presets.make_config(**{**SMALL, "lr": 3e-3, "ent_coef": 0.0})
    env, env_params, trainer = train.cached_trainer(
        cfg, train.make_env_config(ENV), tuple(jax.devices())
    )
    ts = trainer.init(jax.random.PRNGKey(cfg.seed), hparams.HParams.create(cfg))
    _, m = trainer.run_chunk(ts, 1)
    rows = [r for r in train.read_metrics(out) if r["update"] == 0 and r["point"] == 2]
    for s, r in enumerate(rows):
        for k in ("policy_loss", "value_loss", "entropy", "kl", "episode_return_mean"):
            assert r[k] == pytest.approx(float(m[k][0, s]), rel=1e-4, abs=1e-6), k
    # and the other seeds' grid members are another run
    assert rows[0]["policy_loss"] != rows[1]["policy_loss"]


@pytest.mark.slow
def test_grid_stop_and_resume_is_bit_exact(grid, tmp_path, capsys):
    a, res_a = grid
    b = str(tmp_path / "b")
    cfg = sweep.sweep_config(presets.make_config(**SMALL), GRID)
    res_b = train.train(cfg, ENV, out=b, log=quiet, stop_after_chunks=2, sweep=GRID)
    assert res_b["interrupted"] and res_b["greedy_eval"] == [None] * 8
    with pytest.raises(train.ResumeError, match="keeps its grid"):
        train.train(cfg, ENV, resume=b, log=quiet, sweep={"lr": (1e-3,)})
    res_b2 = cli_train.main(["--resume", b])  # the grid comes from config.json
    assert _rows(a) == _rows(b) and train.read_metrics(b)[-1]["hp_lr"] == 3e-3
    _leaves_equal(res_a["state"], res_b2["state"])
    assert res_a["greedy_eval"] == res_b2["greedy_eval"]
    assert res_b2["best"]["member"] == res_a["best"]["member"]


@pytest.mark.slow
def test_zero_bound_under_compiled_clipping_is_unclipped():
    env = env_mod.CorridorEnv(env_mod.task.CorridorConfig(n_obstacles=4), pool_size=256)
    small = dict(num_envs=8, num_steps=8, total_steps=128, hidden_sizes=(16,), num_minibatches=2,
                 update_epochs=2, updates_per_chunk=2)  # fmt: skip

    def run(max_grad_norm, points):
        cfg = presets.make_config(max_grad_norm=max_grad_norm, **small)
        tr = ppo.make_train(cfg, env, env.default_params)
        ts, _ = tr.run_chunk(tr.init(jax.random.PRNGKey(0), hparams.HParams.create(cfg, points)), 2)
        return jax.device_get(ts.params)

    clipped = run(0.5, [{"max_grad_norm": 0.0}, {"max_grad_norm": 0.01}])
    unclipped = run(0.0, [{"max_grad_norm": 0.0}, {"max_grad_norm": 0.0}])
    # Member 0 (bound 0) is scaled by exactly 1; XLA fuses the gradients differently when it
    # also takes their norm, so the two programs agree to rounding, not bitwise.
    a, b = (jax.tree_util.tree_leaves(ppo.seed_slice(p, 0)) for p in (clipped, unclipped))
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-7)
    a, b = (jax.tree_util.tree_leaves(ppo.seed_slice(p, 1)) for p in (clipped, unclipped))
    assert max(float(np.max(np.abs(x - y))) for x, y in zip(a, b, strict=True)) > 1e-4
