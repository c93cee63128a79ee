"""``python -m lfjax.merge DIR``: join the per-process shards of a multi-process run.

Under ``jax.distributed`` every process writes its own runs to
``DIR/process-<i>/`` (metrics.csv, summary.json, checkpoint/params.msgpack);
this writes ``DIR/metrics.csv``, ``DIR/summary.json``, ``DIR/checkpoint/``
and, where the run evaluated along the way (``eval_every``), ``DIR/evals.csv``,
as a one-process run of the same runs would have. Each shard keeps its own
``clock.csv``: the processes' clocks are separate, so there is no one-process
clock to write (``python -m benchmarks.clock DIR`` reads every shard's).
Shards that live on other hosts must be copied into DIR first.
"""

from __future__ import annotations

import csv
import io
import json
import sys
from pathlib import Path

import jax
import numpy as np
from flax import serialization

from lfjax.config import make_config
from lfjax.hyper import sweep_points
from lfjax.io.store import _mean, atomic_write_bytes, atomic_write_text, summarize_grid

# summary fields that are per run, concatenated in process (= run) order
_PER_RUN = ("runs", "final_return", "train_return", "greedy_return")


def shard_dirs(out: Path) -> list[Path]:
    return sorted((p for p in Path(out).glob("process-*") if p.is_dir()), key=lambda p: int(p.name.split("-")[1]))


def missing_shards(out: Path, num_processes: int) -> list[int]:
    have = {int(p.name.split("-")[1]) for p in shard_dirs(out) if (p / "summary.json").is_file()}
    return [i for i in range(num_processes) if i not in have]


def merge_rows(shards: list[Path], name: str, dest: Path) -> None:
    """The shards' ``name`` CSV files as one, in a one-process run's order.

    A one-process run writes chunk-major (or point-major), then in run order; the
    shards hold consecutive blocks of runs, so a stable sort on ``env_steps`` of
    the shards' rows, concatenated in shard order, gives that order back.
    """
    header, rows = None, []
    for d in shards:
        with open(d / name, newline="") as f:
            r = list(csv.reader(f))
        if header is not None and r[0] != header:
            raise SystemExit(f"error: {d / name}: columns {r[0]} differ from the first shard's {header}")
        header = header or r[0]
        rows += r[1:]
    col = header.index("env_steps")
    rows.sort(key=lambda row: int(row[col]))
    # Built whole, then swapped in: a merge that dies mid-write (disk full, a kill)
    # leaves the previous file as it was rather than a truncated one.
    buf = io.StringIO(newline="")
    w = csv.writer(buf)
    w.writerow(header)
    w.writerows(rows)
    atomic_write_text(dest, buf.getvalue())


def merge(out: Path) -> dict:
    out = Path(out)
    shards = shard_dirs(out)
    if not shards:
        raise SystemExit(f"error: {out} holds no process-<i>/ shards to merge")
    n = json.loads((shards[0] / "summary.json").read_text()).get("num_processes", len(shards))
    gone = missing_shards(out, n)
    if gone:
        raise SystemExit(f"error: {out}: shards of process(es) {gone} missing (no process-<i>/summary.json)")
    merge_rows(shards, "metrics.csv", out / "metrics.csv")
    evaluated = [(d / "evals.csv").is_file() for d in shards]
    if any(evaluated):
        if not all(evaluated):
            lack = [d.name for d, e in zip(shards, evaluated, strict=True) if not e]
            raise SystemExit(f"error: {out}: {', '.join(lack)} lack the evals.csv the other shards have")
        merge_rows(shards, "evals.csv", out / "evals.csv")
    parts = [json.loads((d / "summary.json").read_text()) for d in shards]
    summary = dict(parts[0])
    for k in _PER_RUN:
        summary[k] = [x for p in parts for x in p[k]]
    summary["eval_return_per_head"] = {
        h: [x for p in parts for x in p["eval_return_per_head"][h]] for h in parts[0]["eval_return_per_head"]
    }
    for k in ("final_return", "train_return", "greedy_return"):
        summary[f"{k}_mean"] = _mean(summary[k])
    for k in ("eval_capped_episodes", "greedy_capped_episodes"):
        summary[k] = sum(p[k] for p in parts)
    summary["steps_per_second"] = sum(p["steps_per_second"] for p in parts)
    for k in ("wall_seconds", "train_seconds", "eval_seconds"):
        summary[k] = max(p[k] for p in parts)
    if "sweep" in summary:
        points = sweep_points(make_config(json.loads((out / "config.json").read_text())))
        summary["sweep"] = summarize_grid(points, summary["runs"], summary["final_return"], summary["train_return"])
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
    # parameters: runs on the leading axis, concatenated
    trees = [serialization.msgpack_restore((d / "checkpoint" / "params.msgpack").read_bytes()) for d in shards]
    merged = jax.tree.map(lambda *xs: np.concatenate(xs), *trees)
    (out / "checkpoint").mkdir(exist_ok=True)
    atomic_write_bytes(out / "checkpoint" / "params.msgpack", serialization.msgpack_serialize(merged))
    meta = json.loads((shards[0] / "checkpoint" / "meta.json").read_text())
    meta["runs"] = summary["runs"]
    atomic_write_text(out / "checkpoint" / "meta.json", json.dumps(meta, indent=2))
    print(f"lfjax: merged {len(shards)} shards into {out}", flush=True)
    return summary


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m lfjax.merge DIR", file=sys.stderr)
        return 2
    merge(Path(argv[0].removeprefix("out=")))
    return 0


if __name__ == "__main__":
    sys.exit(main())
