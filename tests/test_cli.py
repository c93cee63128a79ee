"""The command line as a user runs it: outputs, bad input, same seed same result."""

import csv
import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from lfjax.config import make_config
from lfjax.train import make_train, seed_keys, tail_return

TINY = [
    "env=breakout",
    "total_steps=3000",
    "learning_starts=1000",
    "num_envs=4",
    "layers=[16,8]",
    "batch_size=16",
    "buffer_size=2000",
    "eval_episodes=3",
    "eval_max_steps=200",
    "log_interval=500",
    "num_seeds=2",
]


def run_cli(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "lfjax.train", *args], capture_output=True, text=True, cwd=cwd, timeout=600
    )


# With the tensorboard extra installed the smoke run also writes out/tb/ (checked below).
HAVE_TB = importlib.util.find_spec("tensorboardX") is not None and importlib.util.find_spec("tensorboard") is not None


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "out"
    res = run_cli(*TINY, f"out={out}", "progress=false", *(["tensorboard=true"] if HAVE_TB else []))
    assert res.returncode == 0, res.stderr
    return out, res


def test_smoke_run_writes_every_output(smoke_run):
    out, res = smoke_run
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["env"] == "breakout" and cfg["layers"] == [16, 8] and cfg["num_seeds"] == 2
    summary = json.loads((out / "summary.json").read_text())
    for key in (
        "env",
        "agent",
        "total_steps",
        "num_seeds",
        "final_return",
        "train_return",
        "greedy_return",
        "eps_anneal_env_steps",
        "steps_per_second",
        "wall_seconds",
        "num_params",
        "update_macs",
    ):
        assert key in summary, key
    assert summary["total_steps"] == 3000 and summary["num_seeds"] == 2
    assert len(summary["final_return"]) == 2
    assert set(summary["eval_return_per_head"]) == {"act", "cell0", "cell1", "mean0-1"}
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    assert len(rows) == 2 * 6  # 2 seeds x 3000 / 500 chunks
    assert {"loss_cell0", "loss_cell1", "q_mean_cell0", "q_mean_cell1", "return_mean"} <= set(rows[0])
    assert np.isfinite(float(rows[-1]["loss_cell1"]))
    assert (out / "checkpoint" / "params.msgpack").stat().st_size > 0
    assert "final_return" in res.stdout


@pytest.mark.skipif(not HAVE_TB, reason="the tensorboard extra is not installed: pip install -e '.[tensorboard]'")
def test_cli_tensorboard_holds_every_metrics_row(smoke_run):
    from tests.test_tensorboard import assert_events_hold_rows

    out, _ = smoke_run
    assert sorted(p.name for p in (out / "tb").iterdir()) == ["seed0", "seed1"]
    assert_events_hold_rows(out, 2)


def test_cli_matches_pure_train_and_is_reproducible(smoke_run):
    """The CLI's chunked driver gives what make_train(cfg)(key) gives, seed by seed."""
    out, _ = smoke_run
    cfg = make_config(json.loads((out / "config.json").read_text()))
    outs = jax.jit(jax.vmap(make_train(cfg)))(seed_keys(cfg.seed, cfg.num_seeds))
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    for seed in range(2):
        cli_ret = [float(r["return_mean"]) for r in rows if int(r["seed"]) == seed]
        cli_loss = [float(r["loss_cell0"]) for r in rows if int(r["seed"]) == seed]
        np.testing.assert_allclose(cli_ret, np.asarray(outs.metrics.return_mean[seed]), rtol=1e-5, equal_nan=True)
        np.testing.assert_allclose(cli_loss, np.asarray(outs.metrics.loss[seed, :, 0]), rtol=1e-4, equal_nan=True)
    summary = json.loads((out / "summary.json").read_text())
    np.testing.assert_allclose(summary["final_return"], np.asarray(outs.eval.returns[:, 0]).mean(-1), rtol=1e-6)
    np.testing.assert_allclose(summary["greedy_return"], np.asarray(outs.eval.greedy_returns).mean(-1), rtol=1e-6)
    # the paper's metric, from the pure run's chunk metrics: the episodes of the last 5% of chunks
    want = tail_return(np.asarray(outs.metrics.episodes), np.asarray(outs.metrics.return_mean))
    np.testing.assert_allclose(summary["train_return"], want, rtol=1e-5)
    # and the pure function is deterministic
    again = jax.jit(jax.vmap(make_train(cfg)))(seed_keys(cfg.seed, cfg.num_seeds))
    for a, b in zip(jax.tree.leaves(outs.metrics), jax.tree.leaves(again.metrics), strict=True):
        np.testing.assert_array_equal(a, b)


def test_a_rerun_loads_its_programs_from_the_compile_cache_with_the_same_numbers(tmp_path):
    import os

    cache = tmp_path / "home" / "lfjax" / "xla"  # the default place, under XDG_CACHE_HOME
    # jax caches only compiles over 1 s by default; the suite's -O0 programs are quicker
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path / "home"), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    for var in ("JAX_COMPILATION_CACHE_DIR", "LFJAX_COMPILE_CACHE"):
        env.pop(var, None)
    args = [*TINY[:-1], "num_seeds=1", "progress=false"]

    def run(out, **extra):
        res = subprocess.run(
            [sys.executable, "-m", "lfjax.train", *args, f"out={out}"],
            capture_output=True,
            text=True,
            timeout=600,
            env=dict(env, **extra),
        )
        assert res.returncode == 0, res.stderr[-2000:]
        return (out / "metrics.csv").read_text(), json.loads((out / "summary.json").read_text())

    first, s1 = run(tmp_path / "a")
    entries = sorted(p.name for p in cache.iterdir())
    assert entries, "nothing written to the compile cache"
    again, s2 = run(tmp_path / "b")
    assert again == first and s2["final_return"] == s1["final_return"]
    assert sorted(p.name for p in cache.iterdir()) == entries  # every program was found, none recompiled
    run(tmp_path / "c", LFJAX_COMPILE_CACHE="off", XDG_CACHE_HOME=str(tmp_path / "other"))
    assert not (tmp_path / "other" / "lfjax").exists()  # (matplotlib keeps its own cache there)


def test_seed_i_does_not_depend_on_num_seeds():
    k2 = seed_keys(3, 2)
    k1 = seed_keys(3, 1)
    assert np.array_equal(jax.random.key_data(k2[0]), jax.random.key_data(k1[0]))


BAD = [
    (["colour=red"], "unknown key 'colour'"),
    (["total_step=10"], "did you mean total_steps"),
    (["env=pong"], "env='pong' is not accepted"),
    (["agent=ppo"], "agent='ppo' is not accepted"),
    (["preset=gpu"], "preset='gpu' is not accepted"),
    (["total_steps=-5"], "total_steps=-5: must be >= 1"),
    (["total_steps=lots"], "expected an integer"),
    (["gamma=1.5"], "gamma=1.5: must be in [0, 1]"),
    (["layers=[]"], "need at least one cell"),
    (["batch_size=500", "buffer_size=100"], "larger than buffer_size"),
    (["progress=maybe"], "expected a boolean"),
    (["num_envs=3", "train_every=4"], "one must divide the other"),
    (["agent=dqn_minatar", "env=cartpole"], "needs an image observation"),
    (["breakout"], "is not key=value"),
]


@pytest.mark.parametrize("args,msg", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_input_exits_2_with_one_line(args, msg, tmp_path):
    res = run_cli(*args, f"out={tmp_path / 'o'}")
    assert res.returncode == 2
    assert "Traceback" not in res.stderr
    lines = [ln for ln in res.stderr.strip().splitlines() if ln]
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    assert msg in lines[0], lines[0]


def test_refuses_to_overwrite_a_run(smoke_run):
    out, _ = smoke_run
    res = run_cli(*TINY, f"out={out}")
    assert res.returncode == 2 and "already holds files" in res.stderr


def test_saved_policy_loads_and_plays(smoke_run):
    from lfjax import envs
    from lfjax.io import policy

    out, _ = smoke_run
    pi = policy.load(out, seed=1)
    spec = envs.make_env("breakout")
    obs, state = spec.env.reset(jax.random.key(0), spec.params)
    pi.reset()
    for i in range(5):
        a = pi.act(obs, epsilon=0.05, key=jax.random.key(i))
        assert 0 <= a < 3
        obs, state, *_ = spec.env.step(jax.random.key(100 + i), state, a, spec.params)
    assert pi.q_values(obs).shape == (2, 3)  # two cells, three actions
    # the greedy action is the acting head's argmax
    cell1 = policy.load(out, seed=1, head="cell1")
    cell1.reset()
    pi.reset()
    q = pi.q_values(obs)
    assert int(np.argmax(q[1])) == cell1.act(obs)


def test_evaluate_cli(smoke_run):
    out, _ = smoke_run
    res = subprocess.run(
        [sys.executable, "-m", "lfjax.evaluate", f"out={out}", "episodes=2", "video=true"],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stderr
    result = json.loads(next(ln for ln in res.stdout.splitlines() if ln.startswith("{")))
    assert set(result["return_per_head"]) == {"act", "cell0", "cell1", "mean0-1"}
    assert len(result["return_per_head"]["act"]) == 2
    from PIL import Image

    gif = Image.open(out / "episode.gif")
    assert gif.n_frames >= 2 and gif.size == (160, 160)  # 10x10 MinAtar grid, 16 px a cell
    res = subprocess.run([sys.executable, "-m", "lfjax.evaluate", "out=/nonexistent"], capture_output=True, text=True)
    assert res.returncode == 2 and res.stderr.startswith("error: ") and "Traceback" not in res.stderr


def test_evaluate_plays_the_saved_policy_on_another_env(smoke_run, capsys):
    from lfjax import evaluate

    out, _ = smoke_run
    # Asterix: the same 400 observation entries, but 5 actions against Breakout's 3
    assert evaluate.main([f"out={out}", "env=asterix"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (
        "error: env=asterix: 400 observation entries and 5 actions; "
        "the run's policy (env=breakout) reads 400 and scores 3"
    )
    pytest.importorskip("minatar", reason="minatar is not installed: pip install -e '.[gymnasium]'")
    # the original numpy game (on the host) in place of gymnax's: same episodes asked, per seed and head
    assert evaluate.main([f"out={out}", "env=gymnasium:MinAtar/Breakout-v1", "episodes=2"]) == 0
    result = json.loads(next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("{")))
    assert result["episodes"] == 2 and set(result["return_per_head"]) == {"act", "cell0", "cell1", "mean0-1"}
    assert len(result["return_per_head"]["act"]) == 2


def test_evaluate_plays_a_run_trained_on_data_shards(smoke_run, tmp_path, capsys):
    # the default run trains on 2 data shards (devices of its own process); its
    # parameters are one set, and the evaluation plays them on one device
    from lfjax import evaluate

    out, _ = smoke_run
    shutil.copytree(out / "checkpoint", tmp_path / "checkpoint")
    cfg = json.loads((out / "config.json").read_text())
    (tmp_path / "config.json").write_text(json.dumps(dict(cfg, data_shards=2)))
    assert evaluate.main([f"out={tmp_path}", "episodes=2"]) == 0
    result = json.loads(next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("{")))
    assert len(result["return_per_head"]["act"]) == cfg["num_seeds"]


def test_distill_fits_students_to_a_saved_run_and_plays_them(smoke_run, tmp_path, capsys):
    """experiments.distill end to end: the smoke run as the teacher, two students."""
    from experiments import distill

    out, _ = smoke_run
    args = [f"teacher={out}", "seed=1", "students=dqn,lf", "states=400", "envs=4", "updates=30", "episodes=2"]
    res = distill.main([*args, f"out={tmp_path / 'd.json'}"])
    saved = json.loads((tmp_path / "d.json").read_text())
    assert saved == json.loads(json.dumps(res)) and saved["seed"] == 1 and saved["env"] == "breakout"
    assert (saved["states"], saved["held_out"]) == (400, 40)
    assert set(saved["students"]) == {"dqn", "lf"}
    lf = saved["students"]["lf"]
    assert lf["play"]["heads"] == ["act", "cell0", "cell1", "cell2", "mean0-1", "mean0-2"]
    assert len(lf["q_mse"]) == len(lf["greedy_agreement"]) == 6 and len(lf["train_loss_end"]) == 3
    assert "| lf | " in capsys.readouterr().out
    # a student's numbers do not depend on which others the command fits
    alone = distill.main([*args[:2], "students=lf", *args[3:], f"out={tmp_path / 'lf.json'}"])
    assert alone["students"]["lf"] == res["students"]["lf"]
    res = subprocess.run(
        [sys.executable, "-m", "experiments.distill", f"teacher={tmp_path / 'none'}"], capture_output=True, text=True
    )
    assert res.returncode == 2 and res.stderr.startswith("error: ") and len(res.stderr.strip().splitlines()) == 1


EVAL_BAD = [
    (["episodes=lots"], "episodes='lots': expected an integer"),
    (["episode=3"], "unknown key 'episode' (did you mean episodes?); accepted keys: env, episodes, epsilon, out, seed"),
    (["video=maybe"], "video='maybe': expected a boolean"),
    (["epsilon=2"], "epsilon=2.0: must be in [0, 1]"),
    (["episodes=0"], "episodes=0: must be >= 1"),
    (["runs/x"], "argument 'runs/x' is not key=value"),
]


@pytest.mark.parametrize("args,msg", EVAL_BAD, ids=[" ".join(a) for a, _ in EVAL_BAD])
def test_evaluate_bad_input_exits_2_with_one_line(args, msg, tmp_path, capsys):
    from lfjax import evaluate

    assert evaluate.main([f"out={tmp_path}", *args]) == 2
    lines = [ln for ln in capsys.readouterr().err.strip().splitlines() if ln]
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    assert msg in lines[0], lines[0]
    assert evaluate.main(["episodes=2"]) == 2
    assert "out=DIR is required" in capsys.readouterr().err


def test_evaluate_errors_read_like_train(tmp_path):
    """The same mistake gets the same one-line message from both commands (config's parser)."""

    def err(module, *args):
        res = subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, timeout=600)
        assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
        return res.stderr.strip()

    out = f"out={tmp_path / 'o'}"
    assert (
        err("lfjax.evaluate", out, "seed=x")
        == err("lfjax.train", out, "seed=x")
        == ("error: seed='x': expected an integer")
    )
    ev, tr = err("lfjax.evaluate", out, "sed=1"), err("lfjax.train", out, "sed=1")
    assert (
        ev.split("; accepted keys: ")[0]
        == tr.split("; accepted keys: ")[0]
        == ("error: unknown key 'sed' (did you mean seed?)")
    )
    assert ev.endswith("; accepted keys: env, episodes, epsilon, out, seed, video")


HELPED = [
    ("lfjax.train", "usage: python -m lfjax.train"),
    ("lfjax.evaluate", "usage: python -m lfjax.evaluate"),
    ("experiments.run", "NAME: one of minatar"),
    ("experiments.sweeps", "NAME: one of asterix"),
    ("experiments.report", "python -m experiments.report"),
    ("experiments.distill", "python -m experiments.distill teacher=DIR"),
    ("experiments.env_check", "python -m experiments.env_check"),
]


@pytest.mark.parametrize("module,usage", HELPED, ids=[m for m, _ in HELPED])
def test_every_command_prints_its_usage_on_help_and_runs_nothing(module, usage, tmp_path):
    # from an empty directory: a command that ran instead of printing would write there or fail
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    cmd = [sys.executable, "-m", module, "--help"]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=120, env=env)
    assert res.returncode == 0, res.stderr
    assert usage in res.stdout
    assert list(tmp_path.iterdir()) == []
