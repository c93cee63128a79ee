"""The command lines' unrolled threefry against jax's rolled CPU lowering, whole training.

``python -m benchmarks.threefry_ab [--rows breakout:lf:replay,seaquest:lf:pqn,breakout:dqn:replay]
[--rounds 3] [--chunks 5] [--out FILE]``

Each row (``ENV:AGENT:LEARNER``, the cpu preset, one seed, one device) runs in a
child process per lowering (``LFJAX_THREEFRY=rolled`` or not, :mod:`lfjax.drivers.threefry`),
the two interleaved in every round: the median of ``--chunks`` train chunks as
:func:`benchmarks.timing.timed_chunks` times them (replay: 8,000 env steps a chunk;
pqn: 16,384). Printed: each round's env steps/s and unrolled / rolled, and the
median ratio per row. The numbers are the same under both (tests/test_threefry.py);
only the time is measured, so nothing else should run.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

from lfjax.drivers.threefry import ENV

CHILD = """
import json, sys
from benchmarks.timing import timed_chunks
from lfjax.config import make_config
env, agent, learner = sys.argv[1].split(":")
steps = 16384 if learner == "pqn" else 8000
cfg = make_config(env=env, preset="cpu", agent=agent, learner=learner, progress=False, data_shards=1,
                  log_interval=steps, learning_starts=steps, total_steps=steps * (int(sys.argv[2]) + 4))
r = timed_chunks(cfg, int(sys.argv[2]))
print(json.dumps(dict(env_steps_per_s=r["env_steps_per_s"], first_chunk_s=r["first_chunk_s_incl_compile"])))
"""


def parse_row(text: str) -> str:
    parts = text.split(":")
    if len(parts) != 3 or parts[2] not in ("replay", "pqn"):
        raise SystemExit(f"threefry_ab: row {text!r}; accepted: ENV:AGENT:LEARNER, LEARNER replay or pqn")
    return text


def child(row: str, mode: str, chunks: int) -> dict:
    env = dict(os.environ, **{ENV: mode})
    out = subprocess.run(
        [sys.executable, "-c", CHILD, row, str(chunks)], capture_output=True, text=True, env=env, timeout=1800
    )
    if out.returncode != 0:
        raise SystemExit(f"threefry_ab: {row} ({mode}) failed: {out.stderr[-500:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", default="breakout:lf:replay,seaquest:lf:pqn,breakout:dqn:replay")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--chunks", type=int, default=5)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    rows = [parse_row(r) for r in args.rows.split(",")]
    res = {row: [] for row in rows}
    for rnd in range(args.rounds):
        for row in rows:
            pair = {mode: child(row, mode, args.chunks) for mode in ("rolled", "unrolled")}
            ratio = pair["unrolled"]["env_steps_per_s"] / pair["rolled"]["env_steps_per_s"]
            res[row].append(dict(pair, ratio=ratio))
            print(
                f"round {rnd + 1} {row}: rolled {pair['rolled']['env_steps_per_s']:,.0f}, unrolled "
                f"{pair['unrolled']['env_steps_per_s']:,.0f} env steps/s ({ratio:.2f}x)",
                flush=True,
            )
    for row, rounds in res.items():
        print(f"{row}: median unrolled / rolled {statistics.median(r['ratio'] for r in rounds):.2f}x")
    if args.out:
        args.out.write_text(json.dumps(dict(rounds=args.rounds, chunks=args.chunks, rows=res), indent=1))


if __name__ == "__main__":
    main()
