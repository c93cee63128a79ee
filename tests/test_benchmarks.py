"""The benchmark module runs at a tiny size and writes valid JSON (no timings asserted)."""

import json
import subprocess
import sys


def test_throughput_quick(tmp_path):
    res = subprocess.run(
        [sys.executable, "-m", "benchmarks.throughput", "--quick", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=900,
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
    assert "## Targets (issue 4)" in md and "vmapped seeds >= 4x sequential" in md


def test_targets_are_judged_from_the_figures():
    from benchmarks.throughput import render_targets, targets

    def upd(agent, lu, batch, mfu):
        return dict(agent=agent, context="stored", layer_update=lu, batch=batch, mfu=mfu)

    res = dict(
        update_ratio_lf_over_dqn={
            "stored_vmap_batch32": 0.5,
            "stored_fused_batch32": 1.25,
            "burn_in_fused_batch32": 9.0,  # not a stored row: must not count
            "stored_fused_batch256": 1.1,
        },
        update=[upd("lf", "fused", 32, 0.9), upd("lf", "vmap", 256, 0.2), upd("lf", "fused", 256, 0.55)],
        seed_scaling=[dict(seeds=1, speedup=1.0), dict(seeds=16, speedup=3.9)],
        anchors=[
            dict(
                label="ad reference settings at batch 32",
                env_steps_per_s=220.0,
                anchor_env_steps_per_s=54.0,
                ratio=220 / 54,
            ),
            dict(
                label="dqn_minatar paper settings", env_steps_per_s=600.0, anchor_env_steps_per_s=316.0, ratio=600 / 316
            ),
        ],
    )
    got = {t["target"]: (t["measured"], t["met"]) for t in targets(res)}
    assert got["LF update >= 1.2x matched DQN, stored, batch 32"] == ("1.25x (fused)", True)
    assert got["LF update >= 1.2x matched DQN, stored, batch 256"] == ("1.10x (fused)", False)
    assert got["LF update MFU >= 50% at batch 256"] == ("55% (fused)", True)
    assert got["16 vmapped seeds >= 4x sequential"][1] is False
    assert got["ad reference settings at batch 32 >= 4x 54.0"][1] is True
    assert got["dqn_minatar paper settings >= 2x 316.0"][1] is False
    md = "\n".join(render_targets(res))
    assert "What limits the missed ones" in md and "input gradient through W_q" in md
