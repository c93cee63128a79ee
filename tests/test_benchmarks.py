"""The benchmark module runs at a tiny size and writes valid JSON (no timings asserted)."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks import clock


def test_throughput_quick(tmp_path):
    # Only that every row is made and rendered is checked here, never a speed: XLA's
    # backend at -O0 compiles the ~15 programs in about half the time.
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0"
    res = subprocess.run(
        [sys.executable, "-m", "benchmarks.throughput", "--quick", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=900,
        env=dict(os.environ, XLA_FLAGS=flags.strip()),
    )
    assert res.returncode == 0, res.stderr[-2000:]
    files = list((tmp_path / "results").glob("*.json"))
    assert len(files) == 1
    data = json.loads(files[0].read_text())
    keys = ("meta", "matmul_peak", "memory_bandwidth", "update", "update_ratio_lf_over_dqn", "vmap_vs_loop", "train")
    keys += ("seed_scaling", "seed_scaling_acting")
    for key in (*keys, "sweep_devices"):
        assert key in data, key
    assert data["meta"]["jax"] and data["meta"]["cpu_count"] >= 1
    assert all(r["updates_per_s"] > 0 for r in data["update"])
    assert [r["devices"] for r in data["sweep_devices"]["rows"]] == [1, 4]
    md = (tmp_path / "RESULTS-quick.md").read_text()
    assert md.startswith("# Throughput results")
    assert "## Targets (issue 15)" in md and "LF training >= 1.0x DQN, cpu preset, breakout" in md
    assert "Skipped: not run (--quick)" in md


def test_targets_are_judged_from_the_figures():
    from benchmarks.throughput import render_targets, targets

    def upd(agent, lu, batch, mfu):
        return dict(agent=agent, context="stored", layer_update=lu, batch=batch, mfu=mfu)

    def train(env, agent, lu, sps, **kw):
        return dict(env=env, agent=agent, layer_update=lu, env_steps_per_s=sps, **kw)

    def anchor(label, kind, ours, theirs):
        return dict(label=label, anchor=kind, env_steps_per_s=ours, anchor_env_steps_per_s=theirs, ratio=ours / theirs)

    res = dict(
        update_ratio_lf_over_dqn={
            "stored_vmap_batch32": 0.5,
            "stored_fused_batch32": 1.05,
            "burn_in_fused_batch32": 9.0,  # not a stored row: must not count
            "stored_fused_batch256": 0.9,
        },
        update=[upd("lf", "fused", 32, 0.9), upd("lf", "vmap", 256, 0.2), upd("lf", "fused", 256, 0.55)],
        train=[
            train("breakout", "lf", "fused", 2100.0),
            train("breakout", "lf", "loop", 1900.0),
            train("breakout", "lf", "fused @ abc1234 (baseline)", 1000.0, baseline="abc1234"),
            train("breakout", "dqn", "-", 2000.0),
            train("seaquest", "lf", "fused", 900.0),
            train("seaquest", "lf", "fused @ def5678 (today, a fresh process)", 1500.0, fresh_head=True),
            train("seaquest", "lf", "fused @ abc1234 (baseline)", 800.0, baseline="abc1234"),
            train("seaquest", "dqn", "-", 1000.0),
        ],
        anchors=[
            anchor("ad reference settings at batch 32", "ad", 220.0, 54.0),
            anchor("dqn_minatar paper settings, torch 1 thread", "dqn", 1300.0, 260.0),
            anchor("dqn_minatar paper settings, torch 2 threads", "dqn", 600.0, 316.0),
        ],
    )
    got = {t["target"]: (t["measured"], t["met"]) for t in targets(res)}
    assert got["LF update >= 1.0x matched DQN, stored, batch 32"] == ("1.05x (fused)", True)
    assert got["LF update >= 1.0x matched DQN, stored, batch 256"] == ("0.90x (fused)", False)
    assert got["LF training >= 1.0x DQN, cpu preset, breakout"] == ("1.05x (fused)", True)
    assert got["LF training >= 1.0x DQN, cpu preset, seaquest"] == ("0.90x (fused)", False)
    assert got["LF training >= 2x commit abc1234, cpu preset, breakout"] == ("2.10x (2100 against 1000)", True)
    # where the sitting timed today's commit the baseline's way, that row is the one compared
    fresh = ("1.88x (1500 against 800, both in a fresh process)", False)
    assert got["LF training >= 2x commit abc1234, cpu preset, seaquest"] == fresh
    assert got["ad reference settings at batch 32 >= 4x the anchor"][1] is True
    assert got["dqn_minatar paper settings, torch 2 threads >= 4x the anchor"][1] is False
    assert got["dqn_minatar paper settings, torch 1 thread >= 4x the anchor"][1] is True
    md = "\n".join(render_targets(res))
    assert "What limits the missed ones" in md and "in a chain" in md
    # each limit is given under a target it limits, not a met one of the same kind
    assert "- dqn_minatar paper settings, torch 2 threads >= 4x the anchor: One env" in md
    assert "- dqn_minatar paper settings, torch 1 thread" not in md


def test_anchors_are_found_or_skipped_with_a_reason(tmp_path):
    from benchmarks import anchors

    found, why = anchors.find({})
    assert found is None and "LFJAX_ANCHORS is not set" in why
    found, why = anchors.find({"LFJAX_ANCHORS": str(tmp_path), "LFJAX_ANCHOR_TIMERS": str(tmp_path)})
    assert found is None and "missing venv python" in why and "AD timer" in why
    for f in ("venv/bin/python", "ad-paper/src/x", "run_ad_reference.py", "run_minatar_dqn.py"):
        (tmp_path / f).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / f).write_text("")
    found, why = anchors.find({"LFJAX_ANCHORS": str(tmp_path), "LFJAX_ANCHOR_TIMERS": str(tmp_path)})
    assert found is not None and why == "" and found.ad_src == tmp_path / "ad-paper"


def test_profile_update_reads_the_ops_back():
    # The profiler's trace holds one event per executed op: a tiny LF update has
    # its cells' matmuls (dot_general) among them, and every op is counted per update.
    from benchmarks.profile_update import profile, report
    from lfjax.config import make_config

    cfg = make_config(agent="lf", layers=(16, 8), batch_size=8, layer_update="fused")
    res = profile(cfg, "breakout", n=2, calls=1)
    assert res["per"] == 2 and sum(res["count"].values()) > 0
    assert any(name.endswith("dot_general") for name in res["names"].values())
    md = report(res, top=5)
    assert "ops per update" in md and "| kind | ops per update | ms per update |" in md


def test_pqn_benchmark_rows_and_ratios():
    """benchmarks.pqn's rows (PQN's settings, one update per rollout, the replay preset
    beside) and its table; the timing loop is throughput's (test_throughput_quick)."""
    from benchmarks.pqn import configs, render_md

    labelled = configs("breakout", quick=False)
    labels = [label for label, _ in labelled]
    assert labels[:2] == ["pqn lf", "pqn lf, 1 update per rollout"]
    assert {"replay lf (cpu preset)", "replay ad (cpu preset)", "replay dqn (cpu preset)"} <= set(labels)
    cfg = dict(labelled)
    assert (cfg["pqn ad"].num_envs, cfg["pqn ad"].rollout_steps, cfg["pqn ad"].num_epochs) == (128, 32, 2)
    one = cfg["pqn dqn, 1 update per rollout"]
    assert (one.learner, one.num_epochs * one.num_minibatches) == ("pqn", 1)
    assert cfg["replay lf (cpu preset)"].learner == "replay"

    def row(label, sps, learner="pqn"):
        return dict(
            env="breakout", label=label, learner=learner, num_envs=128, layers=[128, 64, 64], env_steps_per_s=sps
        )

    res = dict(
        meta=dict(host="h", cpu_count=2, device="cpu", jax="x", date="d", quick=False),
        rows=[
            row("pqn lf", 20_000.0),
            row("pqn ad", 10_000.0),
            row("pqn dqn", 25_000.0),
            row("replay lf (cpu preset)", 2_000.0, "replay"),
            row("replay ad (cpu preset)", 500.0, "replay"),
        ],
    )
    md = render_md(res, "r.json")
    # each learner's experiment budget at its speed: 10M for pqn, 1M for the replay learner
    assert "| breakout | pqn lf | 128 | [128, 64, 64] | 20,000 | 10M steps: 8.3 min |" in md
    assert "| replay lf (cpu preset) | 128 | [128, 64, 64] | 2,000 | 1M steps: 8.3 min |" in md
    assert (
        "pqn lf / pqn dqn (backprop, matched MLP): 0.80x" in md
        and "pqn lf / replay lf, env steps per second: 10.0x" in md
        and "pqn ad / replay ad, env steps per second: 20.0x" in md
    )


def test_seed_devices_rows_render_from_a_recorded_result():
    """The section throughput writes from benchmarks.seed_devices (too slow for --quick), on
    the recorded sitting's numbers."""
    from pathlib import Path

    from benchmarks.throughput import seed_devices_lines

    rec = json.loads((Path(__file__).parents[1] / "benchmarks/results/2026-12-15-vm-seed-devices.json").read_text())
    lines = seed_devices_lines(rec["seed_devices"])
    assert lines[-2] == "| breakout | lf | 3 | 1576 | 2934 | 1.86x |"
    assert lines[-1] == "| asterix | ad | 2 | 962 | 1260 | 1.31x |"


def test_data_shards_rows_render_from_a_recorded_result():
    """The section throughput writes from benchmarks.data_shards (too slow for --quick)."""
    from pathlib import Path

    from benchmarks.throughput import data_shards_lines

    rec = json.loads(
        (Path(__file__).parents[1] / "benchmarks/results/2026-12-17-vm-data-shards-breakout-lf.json").read_text()
    )
    dqn = dict(rec, agent="dqn", env_steps_per_s={"1": 3192.16, "2": 3874.44})  # LF's rates x 2
    lines = data_shards_lines([rec, dqn])
    assert lines[7] == "| breakout | lf | 1596 | 1937 | 1.21x |"
    assert lines[8] == "| breakout | dqn | 3192 | 3874 | 1.21x |"
    assert lines[-1] == "LF / DQN on breakout: 0.50x on 1 device, 0.50x on 2 shards."


def test_commits_ab_runs_each_commit_the_baselines_way():
    # HEAD twice over, from its own worktree each time: the plumbing, not a speed
    res = subprocess.run(
        [sys.executable, "-m", "benchmarks.commits_ab", "HEAD", "--rounds", "2", "--quick"],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    runs = out["commits"]["HEAD"]["runs"]
    assert out["env"] == "breakout" and len(runs) == 2 and all(x > 0 for x in runs)


def test_eval_shards_times_a_finished_runs_evaluation_on_its_shards_and_on_one_device(tmp_path):
    # the plumbing, not a speed: a tiny pqn run on 2 shards, its evaluation at HEAD on both
    from tests.helpers import cli_check, cli_env, cli_train

    run = [f"out={tmp_path / 'run'}", "env=breakout", "learner=pqn", "total_steps=4096", "num_envs=16"]
    run += ["rollout_steps=8", "num_minibatches=4", "layers=[8,6,6]", "eval_episodes=4", "progress=false"]
    cli_check(cli_train([*run, "data_shards=2"], cli_env()))
    res = subprocess.run(
        [sys.executable, "-m", "benchmarks.eval_shards", str(tmp_path / "run"), "--rounds", "1", "--repeats", "1"]
        + ["--one-device"],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert set(out["rounds"]) == {"HEAD on 2", "HEAD on 1"}
    for key, (row,) in out["rounds"].items():
        assert row["data_shards"] == int(key[-1]) and row["episodes"] == 4 and row["heads"] == 6, row
        assert len(row["eval_s"]) == 1 and out["eval_s_median"][key] > 0


def test_host_env_times_the_experiments_run_on_both_envs():
    """The configs benchmarks.host_env times: the numpy-minatar experiment's, on each env,
    alike in everything else; acting rows time warm-up chunks only; ratios are numpy's
    over gymnax's (the timing loop is throughput's, test_throughput_quick)."""
    from benchmarks import host_env

    jx, nx = host_env.configs("breakout", seeds=3, quick=False)
    assert (jx.env, nx.env) == ("breakout", "gymnasium:MinAtar/Breakout-v1")
    jd, nd = jx.to_dict(), nx.to_dict()
    assert jd.pop("env") != nd.pop("env") and jd == nd
    assert (jx.num_seeds, jx.preset, jx.agent, jx.layers) == (3, "cpu", "lf", (128, 64, 64))
    act = host_env.acting_config(jx)
    assert act.learning_starts >= 3 * act.log_interval
    rows = [
        dict(train_env_steps_per_s=100.0, acting_env_steps_per_s=1000.0, env_alone_env_steps_per_s=1e4),
        dict(train_env_steps_per_s=50.0, acting_env_steps_per_s=100.0, env_alone_env_steps_per_s=1e2),
    ]
    assert host_env.ratios(rows) == dict(train=0.5, acting=0.1, env_alone=0.01)


def test_optimizer_ab_times_the_same_arithmetic_both_ways():
    from benchmarks import optimizer_ab

    for agent, env in (("lf", "breakout"), ("ad", "asterix")):  # unclipped and clipped
        out = optimizer_ab.main(["--agent", agent, "--env", env, "--layers", "8,8", "--steps", "3", "--rounds", "1"])
        assert out["max_param_diff"] < 1e-6, out
        assert set(out["ms_per_step"]) == {"optax", "fused"} and out["fused_over_optax"] > 0


def test_head_weights_times_both_forms_at_each_shape(capsys):
    from benchmarks import head_weights

    assert head_weights.main(["--batch", "4", "--rounds", "1", "--reps", "2"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    rows = {(r["actions"], r["units"], r["pass"]): r for r in out["rows"]}
    assert set(rows) == {(a, w, p) for a, w in head_weights.SHAPES for p in ("forward", "forward+backward")}
    assert all(r["einsum_us"] > 0 and r["head_weights_us"] > 0 for r in rows.values())


def test_burn_in_ab_times_a_hoisted_burn_in_that_is_lfjaxs_to_float_rounding(capsys):
    import jax.numpy as jnp

    from benchmarks import burn_in_ab

    # episode starts inside the windows: the hoisted loop must reset where lfjax's does
    for agent in ("lf", "ad"):  # the observation in cell 0 only / in every cell (input skip)
        _, _, spec, params, batch = burn_in_ab.setup(agent, "breakout", 6)
        x, first = batch.obs[:, :-1].astype(jnp.float32), batch.is_first[:, :-1]
        first = first.at[:, 4].set(True)
        ref = burn_in_ab.lfjax_burn_in(params, spec, x, first)
        got = burn_in_ab.hoisted(params, spec, x, first)
        assert float(jnp.max(jnp.abs(got - ref))) < 1e-4 * (1 + float(jnp.max(jnp.abs(ref)))), agent
        assert float(jnp.max(jnp.abs(got - burn_in_ab.hoisted(params, spec, x, first.at[:, 4].set(False))))) > 1e-3
    assert burn_in_ab.main(["--agent", "lf", "--env", "breakout", "--batch", "4", "--rounds", "1", "--reps", "1"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["max_abs_diff"] < 1e-3 and out["update_ms"] > 0 and out["burn_in_ms"] > 0 and out["speedup"] > 0


def test_matmul_shapes_times_every_shape_at_both_row_counts(capsys):
    from benchmarks import matmul_shapes

    assert matmul_shapes.main(["--rounds", "1", "--reps", "2"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    got = {(r["m"], r["k"], r["n"]) for r in out["rows"]}
    assert got == {(m, k, n) for k, n in matmul_shapes.SHAPES for m in matmul_shapes.ROWS}
    assert all(r["gflops"] > 0 for r in out["rows"]) and out["cores"] >= 1


def test_layer_update_times_the_presets_run_under_each_mode(tmp_path):
    """benchmarks.layer_update: the preset's run with only layer_update changed, every mode
    timed per round, each one's ratio to the preset's own mode (AD's on MinAtar: fused)."""
    from benchmarks.layer_update import configs, main, ratios

    loop, fused = configs("ad", "breakout", ["loop", "fused"], 3, quick=False)
    assert (loop.layer_update, fused.layer_update) == ("loop", "fused") and loop.num_seeds == 3
    assert dict(loop.to_dict(), layer_update="fused") == fused.to_dict()  # nothing else differs
    assert ratios(
        [dict(layer_update="loop", env_steps_per_s=800.0), dict(layer_update="fused", env_steps_per_s=1000.0)], "loop"
    ) == dict(loop=1.0, fused=1.25)
    res = main(["--agent", "ad", "--rounds", "2", "--quick", "--out", str(tmp_path / "r.json")])
    assert res["preset_layer_update"] == "fused" and set(res["ratio_to_preset"]) == {"loop", "fused"}
    assert all(len(r["env_steps_per_s_rounds"]) == 2 and r["env_steps_per_s"] > 0 for r in res["rows"])
    assert json.loads((tmp_path / "r.json").read_text())["rows"][1]["layer_update"] == "fused"
    (pqn,) = configs("lf", "breakout", ["vmap"], 1, quick=False, learner="pqn")
    assert (pqn.learner, pqn.num_envs, pqn.layer_update) == ("pqn", 128, "vmap")


def test_seaquest_ab_times_both_games():
    from benchmarks import seaquest_ab
    from lfjax import envs

    out = seaquest_ab.main(["--envs", "4", "--steps", "8", "--train", "", "--rounds", "2"])
    assert set(out["env_steps_per_s"]) == {"env alone, 4 envs, gymnax", "env alone, 4 envs, lfjax"}
    assert set(out["speedup"]) == {"env alone, 4 envs"} and out["speedup"]["env alone, 4 envs"] > 0
    assert all(len(r) == 2 for r in out["rounds_all"].values())
    with seaquest_ab.game("gymnax"):  # the A side really is gymnax's game
        assert envs.make_env("seaquest").env._env._env.__class__.__name__ == "MinSeaquest"
    assert envs.make_env("seaquest").env._env._env.__class__.__name__ == "CompactSeaquest"
    assert seaquest_ab.training_cfg("pqn").learner == "pqn" and seaquest_ab.training_cfg("replay").env == "seaquest"


def test_clock_reads_each_sittings_chunk_speeds_without_the_evaluations(tmp_path):
    # 2 runs per chunk of 100 env steps; sitting 1: chunks of 10 s (the first 30 s of
    # compile), one with 5 s of evaluation in it; sitting 2 resumed at 200, chunks of 20 s
    rows = "".join(f"{s},{e}\n" for e in (100, 200) for s in (0, 1))
    (tmp_path / "metrics.csv").write_text("seed,env_steps\n" + rows)
    (tmp_path / "clock.csv").write_text(
        "sitting,env_steps,seconds,eval_seconds\n"
        "1,100,30.0,0.0\n1,200,40.0,0.0\n1,300,55.0,5.0\n1,400,65.0,5.0\n"
        "2,300,12.0,0.0\n2,400,32.0,0.0\n"
    )
    res = clock.speed(tmp_path)
    assert res["runs"] == 2
    one, two = res["sittings"]["1"], res["sittings"]["2"]
    assert one["first_chunk_s"] == 30.0 and one["chunks"] == 4 and one["to_env_steps"] == 400
    assert one["env_steps_per_s_median"] == one["env_steps_per_s_min"] == one["env_steps_per_s_max"] == 20.0
    assert one["env_steps_per_s_after_first"] == 20.0  # 600 env steps in 30 s of training
    assert two["first_chunk_s"] == 12.0 and two["env_steps_per_s_median"] == 10.0
    assert "sitting 2: 2 chunks to 400 env steps" in clock.line(res)


def test_clock_reads_each_process_shard_and_skips_chunks_under_a_millisecond(tmp_path, capsys):
    # a multi-process run: no clock.csv at the top, one per process-<i>/ (lfjax.merge keeps them)
    for i, last in ((0, "300,15.0"), (1, "300,10.0")):
        d = tmp_path / f"process-{i}"
        d.mkdir()
        (d / "metrics.csv").write_text("seed,env_steps\n0,100\n0,200\n0,300\n")
        # the 200 -> 200.0005 chunk rounds to 0 s in clock.csv: no rate, not a division by zero
        (d / "clock.csv").write_text(
            f"sitting,env_steps,seconds,eval_seconds\n1,100,5.0,0.0\n1,200,10.0,0.0\n1,250,10.0,0.0\n1,{last},0.0\n"
        )
    assert clock.main([str(tmp_path), "--json", str(tmp_path / "c.json")]) == 0
    res = json.loads((tmp_path / "c.json").read_text())
    assert [Path(r["out"]).name for r in res] == ["process-0", "process-1"]
    one, two = (r["sittings"]["1"] for r in res)
    assert (one["env_steps_per_s_min"], one["env_steps_per_s_max"]) == (10.0, 20.0)  # 100 / 5 s, 50 / 5 s
    assert one["env_steps_per_s_after_first"] == 20.0
    assert two["env_steps_per_s_min"] == two["env_steps_per_s_max"] == 20.0  # only 100 -> 200 took time
    assert two["env_steps_per_s_after_first"] == 40.0
    assert "process-1 (1 runs)" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="no clock.csv, nor process-<i>/clock.csv"):
        clock.main([str(tmp_path / "process-0" / "missing")])


def test_collective_queue_counts_a_trial_that_finishes_and_one_killed_as_hung(capsys):
    from benchmarks import collective_queue

    collective_queue.main(["--calls", "2", "--rounds", "1", "--trials", "1", "--timeout", "300"])
    row = json.loads(capsys.readouterr().out)
    assert row["calls"] == 2 and row["trials"] == 1 and row["hung"] == 0 and len(row["seconds"]) == 1
    assert collective_queue.trial(2, 1, 0, timeout=0.01) is None  # not done in 10 ms: counted as hung


def test_matmul_dtype_gives_every_variant_and_a_training_ratio(capsys, tmp_path):
    from benchmarks import matmul_dtype

    out = tmp_path / "row.json"
    matmul_dtype.main(["--shapes", "8x16x4", "--rounds", "1", "--train", "cartpole:lf:pqn", "--out", str(out)])
    row = json.loads(capsys.readouterr().out)
    assert json.loads(out.read_text()) == row
    gflops = row["shapes"]["8x16x4"]["gflops_median"]
    assert set(gflops) == set(matmul_dtype.VARIANTS) and all(g > 0 for g in gflops.values())
    (train,) = row["train"]
    assert train["env"] == "cartpole" and train["float32"] > 0 and train["bfloat16"] > 0
    assert train["bfloat16_over_float32"] == pytest.approx(train["bfloat16"] / train["float32"])
    with pytest.raises(SystemExit, match="not MxKxN"):
        matmul_dtype.main(["--shapes", "8x16"])
    with pytest.raises(SystemExit, match="not ENV:AGENT:LEARNER"):
        matmul_dtype.main(["--shapes", "8x16x4", "--train", "cartpole:lf"])


def test_chunk_trace_union_and_hlo_classes():
    from benchmarks.chunk_trace import hlo_ops, union_ns

    # overlapping, nested, touching and apart: [0, 5) + [6, 9) = 8
    assert union_ns([(0, 3), (2, 5), (3, 4), (6, 8), (7, 9)]) == 8
    assert union_ns([]) == 0
    hlo = "\n".join(
        [
            "%fused_computation.1 (p0: f32[4,8], p1: f32[8,2]) -> f32[4,2] {",
            "  %p0 = f32[4,8]{1,0} parameter(0)",
            "  %p1 = f32[8,2]{1,0} parameter(1)",
            '  ROOT %dot.3 = f32[4,2]{1,0} dot(%p0, %p1), metadata={op_name="a/closed_call/q"}',
            "}",
            "%fused_computation.2 (p0: f32[4,8], c: f32[]) -> f32[8] {",
            '  ROOT %r = f32[8]{0} reduce(%p0, %c), dimensions={0}, metadata={op_name="a/closed_call/sum"}',
            "}",
            "ENTRY %main (x: f32[4,8], w: f32[8,2]) -> f32[4,2] {",
            "  %ynn_fusion.7 = f32[4,2]{1,0} fusion(%x, %w), kind=kCustom, calls=%fused_computation.1",
            "  %ynn_fusion.8 = f32[8]{0} fusion(%x, %c), kind=kCustom, calls=%fused_computation.2",
            "  ROOT %copy.1 = f32[4,2]{1,0} copy(%ynn_fusion.7)",
            "}",
        ]
    )
    ops = hlo_ops(hlo)
    assert ops["ynn_fusion.7"] == dict(shape="f32[4,2]{1,0}", cls="dot", origin="q")
    assert ops["ynn_fusion.8"]["cls"] == "reduce" and ops["ynn_fusion.8"]["origin"] == "sum"
    assert ops["copy.1"]["cls"] == "copy"


def test_chunk_trace_reads_a_train_chunks_ops(capsys):
    # a tiny run's train chunk under the profiler: its ops are read back, busy is within
    # the traced wall, and the matmuls are found among them
    from benchmarks import chunk_trace

    over = ["layers=[8,6,6]", "num_envs=4", "batch_size=16", "buffer_size=4000", "eval_episodes=1"]
    chunk_trace.main(["--steps", "400", "--top", "3", *over])
    out = capsys.readouterr().out
    assert "a chunk of 400 env steps, 100 updates" in out
    busy, traced = (float(re.search(rf"\b{w} ([\d.]+) s", out).group(1)) for w in ("ops busy", "traced"))
    assert 0 < busy <= traced
    assert re.search(r"^\| dot \| [\d.]+ \| [\d.]+ \|$", out, re.M), out
    with pytest.raises(SystemExit, match="chunk_trace: .*layers"):
        chunk_trace.main(["layers=oops"])


def test_chains_times_one_two_and_two_device_chains(capsys):
    """benchmarks.chains: every row timed (the two-device one in a child with two host
    devices), and the ratios are those of the rows printed."""
    from benchmarks import chains

    res = chains.main(["--rows", "8", "--width", "8", "--depth", "2", "--rounds", "1", "--reps", "1"])
    us = res["us_per_call"]
    assert set(us) == {"one chain", "two chains", "one chain, twice the rows", "two chains on two devices"}
    assert all(v > 0 for v in us.values())
    assert res["two_chains_over_one"] == us["two chains"] / us["one chain"]
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["depth"] == 2


def test_a_chain_is_its_products_and_tanhs():
    import jax.numpy as jnp

    from benchmarks import chains

    x, ws = chains.inputs(3, 4, 2, 1)
    want = jnp.tanh(jnp.tanh(x[0] @ ws[0, 0]) @ ws[0, 1])
    assert jnp.allclose(chains.chain(x[0], list(ws[0])), want)


def test_xla_flags_ab_takes_flag_sets_and_refuses_what_is_not_a_flag():
    from benchmarks.xla_flags_ab import flag_sets

    assert flag_sets("--xla_a=1 --xla_b=2; --xla_c=true;") == ["--xla_a=1 --xla_b=2", "--xla_c=true"]
    for bad in ("", "multi_thread=false", "--xla_a=1; -O2"):
        with pytest.raises(SystemExit, match="accepted: XLA flags"):
            flag_sets(bad)
