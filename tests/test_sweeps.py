"""Hyperparameter sweeps (traced, one compilation) and the run axis sharded
over forced host devices and over two processes on loopback."""

import csv
import json
import re
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest

from lfjax.config import SWEEPABLE, ConfigError, make_config, parse_overrides
from lfjax.drivers.sharding import COLLECTIVE_TIMEOUT_S, devices_for, with_collective_timeout
from lfjax.hyper import Hyper, from_config, run_grid
from lfjax.train import make_train, seed_keys
from tests.helpers import cli_check, cli_env, cli_train, tiny_cfg

# ---------------------------------------------------------------------------
# Parsing and the grid
# ---------------------------------------------------------------------------


def test_sweep_keys_parse_into_a_grid():
    over = parse_overrides(["sweep.lr=[1e-4,3e-4]", "sweep.gamma=[0.99,0.995]", "num_seeds=4"])
    cfg = make_config(over)
    assert cfg.sweep == (("lr", (1e-4, 3e-4)), ("gamma", (0.99, 0.995)))
    g = run_grid(cfg)
    assert g.num_runs == 16 and len(g.points) == 4
    assert g.labels[5] == dict(point=1, lr=1e-4, gamma=0.995, seed=1)
    np.testing.assert_array_equal(g.hyper.gamma[:8], np.float32([0.99] * 4 + [0.995] * 4))
    # config.json round trip (lists) gives the same config
    assert make_config(json.loads(cfg.to_json())) == cfg


@pytest.mark.parametrize(
    "arg, msg",
    [
        ("sweep.layers=[1,2]", "sweep.layers: cannot be swept; sweepable (traced) keys: lr, gamma"),
        ("sweep.gamma=[0.9,1.5]", "sweep.gamma: gamma=1.5: must be in [0, 1]"),
        ("sweep.lr=[]", "sweep.lr='[]': give at least one value"),
        ("sweep.lr=[1e-4,x]", "sweep.lr='x': expected a number"),
    ],
)
def test_bad_sweeps_are_one_line_errors(arg, msg):
    with pytest.raises(ConfigError, match=re.escape(msg)):
        make_config(parse_overrides([arg]))


# ---------------------------------------------------------------------------
# Traced values: one compilation, the same numbers as static ones
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("layer_update", ["vmap", "fused"])
def test_traced_grid_equals_separate_static_runs_and_compiles_once(layer_update):
    """Exactly with the stacked parameter layout (vmap); with the per-cell one
    (loop, fused) to float32 rounding: XLA compiles the run-batched per-cell
    products with another summation order, which parts the losses after ~25 log
    intervals here, while every return stays equal."""
    cfg = tiny_cfg(layer_update=layer_update, total_steps=1600, sweep=(("lr", (1e-3, 3e-3)), ("gamma", (0.9, 0.99))))
    g = run_grid(cfg)
    train = jax.jit(jax.vmap(make_train(cfg)))
    keys = seed_keys(cfg.seed, cfg.num_seeds)[g.seed]
    out = train(keys, g.hyper)
    assert train._cache_size() == 1
    # a second grid of other values reuses the compiled program
    other = g.hyper._replace(lr=g.hyper.lr * 0.5)
    out2 = train(keys, other)
    assert train._cache_size() == 1
    assert not np.allclose(out.metrics.loss, out2.metrics.loss, equal_nan=True)
    # a grid point equals a run of its own with the value set statically: the two
    # corners (both lr and both gamma values; each static run is a compilation)
    for r in (0, len(g.points) - 1):
        point = g.points[r]
        single = make_config(dict(cfg.to_dict(), sweep=(), **point))
        ref = jax.jit(make_train(single))(seed_keys(cfg.seed, 1)[0])
        if layer_update == "vmap":
            np.testing.assert_array_equal(out.metrics.loss[r], ref.metrics.loss)
        else:  # training starts at interval 13: the first ~30 updates
            np.testing.assert_allclose(out.metrics.loss[r, :20], ref.metrics.loss[:20], rtol=2e-5, equal_nan=True)
        np.testing.assert_array_equal(out.eval.returns[r], ref.eval.returns)
    # the values matter: gamma 0.9 and 0.99 (same lr) train differently
    assert not np.allclose(out.metrics.q_mean[0], out.metrics.q_mean[1], equal_nan=True)


def test_hyper_defaults_are_the_config():
    cfg = tiny_cfg(lr=2e-3, gamma=0.9)
    h = from_config(cfg)
    assert float(h.lr) == np.float32(2e-3) and float(h.gamma) == np.float32(0.9)


def test_the_sweepable_keys_are_the_traced_ones():
    # the CLI accepts sweep.KEY for exactly the settings a Hyper record traces
    assert SWEEPABLE == Hyper._fields


# ---------------------------------------------------------------------------
# Devices and processes (subprocesses: the device count is fixed at start-up)
# ---------------------------------------------------------------------------

TINY = [
    "env=cartpole",
    # Exact equality across device groupings holds only while float32 rounding (a
    # device's block of runs is a smaller batch, reduced in another order) flips no
    # action; LayerNorm's reductions make a flip likelier, and one flip parts the
    # trajectories (README, Sweeps: what sharding guarantees). The seed's cell keeps
    # these short runs inside that regime.
    "layer_norm=false",
    "total_steps=1600",
    "layers=[6,4]",
    "num_envs=4",
    "batch_size=8",
    "buffer_size=400",
    "learning_starts=200",
    "eval_episodes=2",
    "eval_max_steps=50",
    "progress=false",
]
# 2x2 grid x 4 seeds = 16 runs, evaluated along the way (evals.csv: sharded and merged too)
GRID = ["sweep.lr=[1e-3,3e-3]", "sweep.gamma=[0.9,0.99]", "num_seeds=4", "eval_every=800"]


def _result(d):
    s = json.loads((d / "summary.json").read_text())
    with open(d / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    evals = None
    if (d / "evals.csv").is_file():
        with open(d / "evals.csv") as f:
            evals = list(csv.DictReader(f))
    return rows, s["final_return"], s["eval_return_per_head"], s["runs"], evals


FLOAT_COLS = ("loss", "q_mean", "h_norm")


def assert_same_result(a, b):
    """Runs, returns, episode counts exactly equal; losses, mean Q and activation norms
    equal up to float32 rounding: a device's block of runs is a smaller batch, which XLA
    may reduce in another order (last-bit differences, like any change of batch size).
    The differences compound over the run's updates: after ~350 updates and a target
    copy they reached 1.05e-5 relative in a loss (README: what sharding guarantees)."""
    rows_a, *rest_a = _result(a)
    rows_b, *rest_b = _result(b)
    assert rest_a == rest_b
    assert len(rows_a) == len(rows_b)
    for ra, rb in zip(rows_a, rows_b, strict=True):
        assert ra.keys() == rb.keys()
        for k in ra:
            if k.startswith(FLOAT_COLS):
                np.testing.assert_allclose(float(ra[k]), float(rb[k]), rtol=1e-4, atol=1e-7)
            else:
                assert ra[k] == rb[k], (k, ra, rb)


@pytest.fixture(scope="module")
def one_device(tmp_path_factory):
    d = tmp_path_factory.mktemp("one") / "run"
    cli_check(cli_train([*TINY, *GRID, f"out={d}"], cli_env()))
    return d


def test_grid_on_four_forced_devices_equals_one_device(one_device, tmp_path):
    d = tmp_path / "four"
    out = cli_check(cli_train([*TINY, *GRID, f"out={d}"], cli_env(devices=4)))
    assert "16 runs (4 grid points x 4 seeds) on 4 device(s)" in out
    assert_same_result(d, one_device)
    s = json.loads((d / "summary.json").read_text())
    assert s["num_devices"] == 4 and len(s["sweep"]) == 4


def test_runs_that_do_not_divide_the_devices_are_padded_and_dropped(tmp_path):
    args = [*TINY, "num_seeds=3"]
    procs = [
        cli_train([*args, f"out={tmp_path / 'four'}"], cli_env(devices=4)),
        cli_train([*args, f"out={tmp_path / 'one'}", "devices=1"], cli_env(devices=4)),
    ]
    outs = [cli_check(p) for p in procs]
    assert "padded to 4" in outs[0]
    assert_same_result(tmp_path / "four", tmp_path / "one")
    assert len(json.loads((tmp_path / "four" / "summary.json").read_text())["final_return"]) == 3


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_on_loopback_equal_one_device(one_device, tmp_path):
    d = tmp_path / "mp"
    port = _free_port()
    procs = [
        cli_train(
            [*TINY, *GRID, f"out={d}"],
            cli_env(
                devices=2,
                LFJAX_COORDINATOR=f"127.0.0.1:{port}",
                LFJAX_NUM_PROCESSES="2",
                LFJAX_PROCESS_ID=str(i),
            ),
        )
        for i in range(2)
    ]
    outs = [cli_check(p) for p in procs]
    assert "merged 2 shards" in outs[0]
    assert (one_device / "evals.csv").is_file()  # so the comparison below covers the merged evals.csv
    for i in range(2):  # each process wrote its own shard: its 8 runs
        assert len(json.loads((d / f"process-{i}" / "summary.json").read_text())["final_return"]) == 8
    assert_same_result(d, one_device)
    # the merged parameters are loadable like a one-process run's
    from lfjax.io import policy

    pi = policy.load(d, seed=3, point=2)
    assert pi.act(np.zeros(4, np.float32)) in (0, 1)


def test_a_merge_that_dies_mid_write_leaves_the_csv_it_would_replace(tmp_path, monkeypatch):
    from lfjax import merge

    shards = []
    for i, steps in enumerate(([100, 200], [100, 200])):
        d = tmp_path / f"process-{i}"
        d.mkdir()
        (d / "metrics.csv").write_text("run,env_steps\n" + "".join(f"{i},{s}\n" for s in steps))
        shards.append(d)
    dest = tmp_path / "metrics.csv"
    merge.merge_rows(shards, "metrics.csv", dest)
    assert [r[0] for r in csv.reader(dest.open())] == ["run", "0", "1", "0", "1"]
    before = dest.read_bytes()

    real_writer = csv.writer

    class DiesAfterHeader:
        def __init__(self, f):
            self.w = real_writer(f)

        def writerow(self, row):
            self.w.writerow(row)

        def writerows(self, rows):
            raise OSError("no space left on device")

    monkeypatch.setattr(merge.csv, "writer", DiesAfterHeader)
    with pytest.raises(OSError, match="no space"):
        merge.merge_rows(shards, "metrics.csv", dest)
    assert dest.read_bytes() == before


def test_partial_multiprocess_env_is_an_error(tmp_path):
    p = cli_train([*TINY, f"out={tmp_path}"], cli_env(LFJAX_COORDINATOR="127.0.0.1:1"))
    _, err = p.communicate(timeout=120)
    assert p.returncode == 2
    assert err.strip().splitlines()[-1].startswith("error: multi-process launch needs all of LFJAX_COORDINATOR")


@pytest.mark.parametrize(
    "runs,visible,want", [(3, 3, 3), (3, 2, 1), (4, 2, 2), (5, 3, 1), (6, 4, 3), (1, 8, 1), (2, 1, 1)]
)
def test_devices_for_fills_the_devices_without_padding(runs, visible, want):
    assert devices_for(runs, visible) == want


def test_split_cpu_before_the_backend_and_after_it(tmp_path):
    code = (
        "from lfjax.drivers.sharding import split_cpu\n"
        "from lfjax.errors import ConfigError\n"
        "print(split_cpu(3))\n"
        "import os\nprint(os.environ['XLA_FLAGS'])\n"
        "try:\n    split_cpu(2)\nexcept ConfigError as e:\n    print('error:', e)\n"
        "print(split_cpu(2, strict=False))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], env=cli_env(), capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.strip().splitlines()
    assert lines[0] == "3"
    assert lines[1] == f"--xla_cpu_collective_call_terminate_timeout_seconds={COLLECTIVE_TIMEOUT_S}"
    assert lines[2] == (
        "error: cpu_devices=2: the XLA backend already started with 3 CPU device(s); "
        "split the CPU before anything runs on it"
    )
    assert lines[3] == "3"


def test_a_device_split_waits_longer_for_a_late_shard_than_xlas_40_s():
    # a flag the user gave stands; otherwise it is added once, beside the others
    flag = "--xla_cpu_collective_call_terminate_timeout_seconds"
    assert with_collective_timeout("") == f"{flag}={COLLECTIVE_TIMEOUT_S}"
    assert with_collective_timeout("--a=1") == f"--a=1 {flag}={COLLECTIVE_TIMEOUT_S}"
    assert with_collective_timeout(f"--a=1 {flag}=5") == f"--a=1 {flag}=5"
    assert with_collective_timeout(with_collective_timeout("")) == with_collective_timeout("")
    assert COLLECTIVE_TIMEOUT_S > 40


def test_experiments_reject_a_bad_cpu_devices(tmp_path):
    from experiments import run as exprun

    assert exprun.main(["classic", "budget=tiny", f"root={tmp_path}", "cpu_devices=0"]) == 2
    assert exprun.main(["classic", "budget=tiny", f"root={tmp_path}", "cpu_devices=two"]) == 2


def test_diagnostic_sweeps_reject_bad_keys_and_durations_in_one_line(capsys):
    from experiments import sweeps

    assert sweeps.main(["breakout", "time_limit=soon"]) == 2
    assert sweeps.main(["breakout", "cpu_device=2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "error: time_limit='soon': expected seconds or a duration such as 90s, 45m, 2h",
        "error: argument 'cpu_device=2': accepted keys cpu_devices, time_limit (and run names)",
    ]
