"""Whole training under other XLA CPU flags, side by side with the defaults.

    python -m benchmarks.xla_flags_ab [--rows breakout:lf:replay,breakout:dqn:replay]
        [--flags "--xla_cpu_multi_thread_eigen=false"] [--rounds 3] [--chunks 5] [--out FILE]

Each row (``ENV:AGENT:LEARNER``: the cpu preset, one seed, one device) runs in a
child process per flag set, the default (no flags) first, all of them in every
round, so that a drift of the machine's speed moves all alike: the median of
``--chunks`` train chunks (:func:`benchmarks.timing.timed_chunks`). ``--flags``
holds the flag sets to try, separated by ``;`` (one set may hold several flags).
Printed: each round's env steps/s and each set's median ratio to the defaults.
A flag may change the numbers (fast math does); this times only, so nothing else
should run while it does.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from benchmarks.timing import child_train_row, parse_train_row

DEFAULT = ""  # the flag set every other is compared with: XLA's defaults


def flag_sets(text: str) -> list[str]:
    sets = [s.strip() for s in text.split(";") if s.strip()]
    bad = [f for s in sets for f in s.split() if not f.startswith("--xla_")]
    if not sets or bad:
        raise SystemExit(f"xla_flags_ab: flags {bad or text!r}; accepted: XLA flags (--xla_...), sets split by ';'")
    return sets


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", default="breakout:lf:replay,breakout:dqn:replay")
    ap.add_argument("--flags", default="--xla_cpu_multi_thread_eigen=false")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--chunks", type=int, default=5)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    rows = [parse_train_row(r, "xla_flags_ab") for r in args.rows.split(",")]
    sets = [DEFAULT, *flag_sets(args.flags)]
    res = {row: {s: [] for s in sets} for row in rows}
    for rnd in range(args.rounds):
        for row in rows:
            for s in sets:
                r = child_train_row(row, args.chunks, {"XLA_FLAGS": s}, "xla_flags_ab")
                res[row][s].append(r["env_steps_per_s"])
                print(f"round {rnd + 1} {row} [{s or 'defaults'}]: {r['env_steps_per_s']:,.0f} env steps/s", flush=True)
    ratios = {
        row: {s: statistics.median(a / b for a, b in zip(v, res[row][DEFAULT], strict=True)) for s, v in by.items()}
        for row, by in res.items()
    }
    for row, by in ratios.items():
        for s, x in by.items():
            if s != DEFAULT:
                print(f"{row} [{s}]: median {x:.2f}x the defaults")
    out = dict(rounds=args.rounds, chunks=args.chunks, env_steps_per_s=res, ratio_to_defaults=ratios)
    print(json.dumps(out))
    if args.out:
        args.out.write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
