"""A trained run's evaluation (every head, as at the run's end) on its data shards,
at several commits, interleaved, each in a fresh process.

    python -m benchmarks.eval_shards OUT [--commits HEAD,fe1aac5] [--rounds 2] [--repeats 2]

``OUT`` is a finished run's directory (``config.json``, ``checkpoint/params.msgpack``),
e.g. ``python -m lfjax.train env=breakout learner=pqn out=OUT``, which one seed
runs on ``data_shards=auto`` (2 on 2+ cores). A trained policy plays long
episodes, as the run's own final evaluation does; a fresh one ends them in a few
steps. Each commit runs from a temporary git worktree (the baseline's way,
:func:`benchmarks.timing.at_commit`) with the run's CPU split, loads the run's
parameters into a fresh state, compiles the evaluation once and times it
``repeats`` times; ``--one-device`` adds the first commit at ``data_shards=1``;
``--seeds N`` evaluates the run's first N seeds only (a 5-seed AD run on Seaquest
evaluates for minutes).
The rounds alternate the order, so that a drift of the machine falls on all rows
alike. Nothing else should run while it does.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

from benchmarks.timing import at_commit

SCRIPT = r"""
import json, sys, time
from pathlib import Path
out, repeats, shards, seeds = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
from lfjax.drivers.sharding import split_cpu_for_data_shards
if shards > 1:
    split_cpu_for_data_shards([f"resume={out}"])
import jax, numpy as np
from lfjax.config import make_config
from lfjax.drivers import driver
from lfjax.io.policy import load_params
cfg, _, params = load_params(out)
if seeds:  # the first seeds of a run of seeds (a sweep's runs are points x seeds)
    params = jax.tree.map(lambda x: x[:seeds], params)
    cfg = make_config(cfg.to_dict(), num_seeds=seeds, devices=0)
s = driver.setup(make_config(cfg.to_dict(), data_shards=shards))
host = driver.to_host(s.layout, driver.initial(s).state)
c = driver.Carry(driver.from_host(s.layout, host._replace(params=jax.tree.map(np.asarray, params))), 0)
t0 = time.perf_counter()
ev = driver.evaluate(s, c)
first = time.perf_counter() - t0
times = []
for _ in range(repeats):
    t0 = time.perf_counter()
    ev = driver.evaluate(s, c)
    times.append(time.perf_counter() - t0)
print(json.dumps(dict(data_shards=s.cfg.data_shards, eval_s=times, first_s_incl_compile=first,
                      episodes=int(ev.returns.shape[-1]), heads=int(ev.returns.shape[1]),
                      act_return=float(np.mean(ev.returns[0, 0])), greedy_return=float(np.mean(ev.greedy_returns[0])))))
"""


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser()
    ap.add_argument("out", help="a finished run's directory")
    ap.add_argument("--commits", default="HEAD", help="COMMIT,COMMIT,... (git revisions)")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--one-device", action="store_true", help="also the first commit on data_shards=1")
    ap.add_argument("--seeds", type=int, default=0, help="evaluate only the run's first N seeds (0: all)")
    ap.add_argument("--json", default="", help="also write the result here")
    a = ap.parse_args(argv)
    out = Path(a.out).resolve()
    run_cfg = json.loads((out / "config.json").read_text())
    shards = run_cfg.get("data_shards", 1)
    if a.seeds and (a.seeds > run_cfg.get("num_seeds", 1) or run_cfg.get("sweep")):
        raise SystemExit(
            f"--seeds {a.seeds}: takes the first of a run's {run_cfg.get('num_seeds', 1)} seeds (not a sweep's)"
        )
    commits = a.commits.split(",")
    rows = [(c, shards) for c in commits] + ([(commits[0], 1)] if a.one_device and shards > 1 else [])
    got: dict[str, list] = {f"{c} on {n}": [] for c, n in rows}
    for rnd in range(a.rounds):
        for c, n in rows if rnd % 2 == 0 else rows[::-1]:
            sha, res = at_commit(c, SCRIPT, [str(out), str(a.repeats), str(n), str(a.seeds)])
            got[f"{c} on {n}"].append(dict(res, commit=sha))
            print(f"round {rnd} {c} ({sha}) data_shards={n}: eval {statistics.median(res['eval_s']):.1f} s", flush=True)
    med = {k: statistics.median(t for r in v for t in r["eval_s"]) for k, v in got.items()}
    result = dict(out=str(out), rounds=got, eval_s_median=med)
    print(json.dumps(result))
    if a.json:
        Path(a.json).write_text(json.dumps(result, indent=2) + "\n")
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
