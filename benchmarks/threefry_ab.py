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
import statistics
from pathlib import Path

from benchmarks.timing import child_train_row, parse_train_row
from lfjax.drivers.threefry import ENV


def parse_row(text: str) -> str:
    return parse_train_row(text, "threefry_ab")


def child(row: str, mode: str, chunks: int) -> dict:
    return child_train_row(row, chunks, {ENV: mode}, "threefry_ab")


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
