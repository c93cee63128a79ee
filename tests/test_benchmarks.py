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
    keys = ("meta", "matmul_peak", "update", "update_ratio_lf_over_dqn", "vmap_vs_loop", "train", "seed_scaling")
    for key in (*keys, "sweep_devices"):
        assert key in data, key
    assert data["meta"]["jax"] and data["meta"]["cpu_count"] >= 1
    assert all(r["updates_per_s"] > 0 for r in data["update"])
    assert [r["devices"] for r in data["sweep_devices"]["rows"]] == [1, 4]
    assert (tmp_path / "RESULTS-quick.md").read_text().startswith("# Throughput results")
