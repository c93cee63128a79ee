"""A run's speed chunk by chunk, from its ``clock.csv``.

    python -m benchmarks.clock OUT [OUT ...] [--json FILE]

A multi-process run's OUT holds one clock per process (``process-<i>/``, which
:mod:`lfjax.merge` leaves as they are): each is read as a run of its own.

For each run directory (``lfjax.train``'s ``out``) and each of its sittings: the
first chunk's seconds (its compile included), then the env steps per second
(all the process's runs) of every later chunk, with the evaluations along the
run taken out: their median, 10th and 90th percentiles, slowest and fastest,
and the sitting's whole rate. A benchmark's few chunks sample one moment of the
machine; a run's clock gives the spread over all of it, so the two can be read
side by side (the machines here change speed within minutes).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

from lfjax.io.store import read_clock
from lfjax.merge import shard_dirs


def runs_per_chunk(out: Path, env_steps: int) -> int:
    """Rows ``metrics.csv`` has at ``env_steps``: the process's runs (seeds x grid points)."""
    with open(out / "metrics.csv", newline="") as f:
        return sum(int(r["env_steps"]) == env_steps for r in csv.DictReader(f))


def sitting_speed(rows: list[dict], runs: int) -> dict:
    """One sitting's rows (in order) -> its chunks' speeds."""
    steps = np.array([r["env_steps"] for r in rows], float)
    train = np.array([r["seconds"] - r["eval_seconds"] for r in rows], float)
    out = dict(chunks=len(rows), first_chunk_s=float(train[0]), to_env_steps=int(steps[-1]))
    if len(rows) < 2:
        return out
    dt = np.diff(train)
    # clock.csv keeps milliseconds: a chunk that took less has no measurable rate
    rate = np.diff(steps)[dt > 0] * runs / dt[dt > 0]
    if rate.size == 0 or train[-1] <= train[0]:
        return out
    p10, med, p90 = np.percentile(rate, [10, 50, 90])
    whole = (steps[-1] - steps[0]) * runs / (train[-1] - train[0])
    return dict(
        out,
        env_steps_per_s_median=float(med),
        env_steps_per_s_p10=float(p10),
        env_steps_per_s_p90=float(p90),
        env_steps_per_s_min=float(rate.min()),
        env_steps_per_s_max=float(rate.max()),
        env_steps_per_s_after_first=float(whole),
    )


def speed(out: Path) -> dict:
    rows = read_clock(out / "clock.csv")
    if not rows:
        raise SystemExit(f"{out}/clock.csv has no rows: no chunk finished")
    runs = runs_per_chunk(out, rows[0]["env_steps"])
    sittings = sorted({r["sitting"] for r in rows})
    per = {str(k): sitting_speed([r for r in rows if r["sitting"] == k], runs) for k in sittings}
    return dict(out=str(out), runs=runs, sittings=per)


def line(res: dict) -> str:
    parts = []
    for k, s in res["sittings"].items():
        text = f"sitting {k}: {s['chunks']} chunks to {s['to_env_steps']:,} env steps, first {s['first_chunk_s']:.1f} s"
        if "env_steps_per_s_median" in s:
            text += (
                f"; then env steps/s median {s['env_steps_per_s_median']:,.0f} "
                f"[p10 {s['env_steps_per_s_p10']:,.0f}, p90 {s['env_steps_per_s_p90']:,.0f}; "
                f"{s['env_steps_per_s_min']:,.0f}-{s['env_steps_per_s_max']:,.0f}], "
                f"all chunks after the first {s['env_steps_per_s_after_first']:,.0f}"
            )
        parts.append(text)
    return f"{res['out']} ({res['runs']} runs): " + "; ".join(parts)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("outs", nargs="+", type=Path, help="run directories with a clock.csv")
    ap.add_argument("--json", default="", help="also write the results to this file")
    a = ap.parse_args(argv)
    outs = []
    for out in a.outs:
        if (out / "clock.csv").is_file():
            outs.append(out)
        elif shards := [d for d in shard_dirs(out) if (d / "clock.csv").is_file()]:
            outs += shards
        else:
            raise SystemExit(
                f"{out}: no clock.csv, nor process-<i>/clock.csv (lfjax.train writes one in every run directory)"
            )
    res = [speed(out) for out in outs]
    for r in res:
        print(line(r))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
