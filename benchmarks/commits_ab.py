"""LF's training row at several commits, interleaved, each in a fresh process.

    python -m benchmarks.commits_ab HEAD,6068b19 [--env breakout] [--rounds 2] [--quick]

The throughput sitting times today's row in its own long-lived process and an
earlier commit's in a fresh one (:func:`benchmarks.timing.baseline_train`);
this runs every commit the baseline's way (a temporary git worktree, a
subprocess, its own cpu preset, the median of 3 train chunks), in rounds whose
order alternates (forward, then reversed), so that a drift of the machine
falls on all of them alike. Prints one line per run and a JSON line with
each commit's runs and mean. Nothing else should run while it does.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from benchmarks.timing import QUICK_TRAIN, baseline_train


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser()
    ap.add_argument("commits", help="COMMIT,COMMIT,... (git revisions)")
    ap.add_argument("--env", default="breakout")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="tiny sizes: checks the plumbing, times nothing")
    args = ap.parse_args(argv)
    commits = args.commits.split(",")
    runs: dict[str, list[float]] = {c: [] for c in commits}
    for rnd in range(args.rounds):
        for c in commits if rnd % 2 == 0 else commits[::-1]:
            sps = baseline_train(c, args.env, QUICK_TRAIN if args.quick else {})["env_steps_per_s"]
            runs[c].append(sps)
            print(f"round {rnd} {c} {sps:.1f} env steps/s", flush=True)
    out = {c: dict(runs=[round(x, 1) for x in v], mean=round(float(np.mean(v)), 1)) for c, v in runs.items()}
    print(json.dumps(dict(env=args.env, commits=out)))
    return out


if __name__ == "__main__":
    main()
