"""One run on one CPU device against the same run split over data shards.

    python -m benchmarks.data_shards [--env breakout] [--agent lf] [--learner replay|pqn] [--shards 2]
                                     [--rounds 3] [--chunks 3] [--bound] [--out FILE]

A single-seed run (the default ``python -m lfjax.train env=breakout``) is one
stream of ops on one XLA CPU device, and the cpu preset's ops are too small for
XLA's own threads: on a 2-core machine one core idles. ``data_shards=N`` splits
the run's envs, replay and every update's batch over N forced host devices and
averages the gradients across them (``lfjax.config.Config.data_shards``); with
``--learner pqn`` each shard rolls out 1/N of the envs and every minibatch is the
shards' parts of it. This times the cpu preset's train chunks (after warm-up and compile) at
``data_shards=1`` on one device and at ``data_shards=N`` on N, one child process
per setting (a process's device count is fixed when XLA starts), the two
alternated for ``--rounds`` rounds so that a drift of the machine's speed moves
both alike; each round's figure is the median of ``--chunks`` chunks.
``--bound`` adds a third setting, what the split could give without its
collectives: N independent seeds of 1/N of the run each (its envs, batch and
``train_every``: the same work per device) sharded over N devices, no
all-reduce (pqn: 1/N of the envs, each minibatch 1/N of the size); the gap
between it and ``data_shards=N`` is what the per-update rendezvous costs. Prints
(and with ``--out`` writes) one JSON object: env steps per second per round,
the medians, and their ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
from pathlib import Path

from benchmarks.timing import child_json, timed_chunks
from lfjax.config import make_config


def measure(env: str, agent: str, shards: int, chunks: int, bound: bool = False, learner: str = "replay") -> dict:
    cfg = make_config(
        env=env, agent=agent, learner=learner, preset="cpu", num_seeds=1, data_shards=shards, progress=False
    )
    if bound:  # N seeds of 1/N of the run each, one per device, nothing shared
        part = dict(num_envs=cfg.num_envs // shards)
        if learner == "replay":
            part.update(batch_size=cfg.batch_size // shards, train_every=max(1, cfg.train_every // shards))
        cfg = make_config(cfg.to_dict(), data_shards=1, num_seeds=shards, devices=shards, **part)
    return dict(data_shards=shards, bound=bound, **timed_chunks(cfg, chunks))


def child(env: str, agent: str, shards: int, chunks: int, bound: bool = False, learner: str = "replay") -> dict:
    args = ["--inner", str(shards), "--env", env, "--agent", agent, "--learner", learner, "--chunks", str(chunks)]
    return child_json("benchmarks.data_shards", args + (["--bound"] if bound else []), shards)


def run(env: str, agent: str, shards: int, rounds: int, chunks: int, bound: bool = False, learner="replay") -> dict:
    """The settings alternated ``rounds`` times: the JSON this prints."""
    settings = {"1": (1, False), str(shards): (shards, False)}
    if bound:
        settings[f"{shards}-independent"] = (shards, True)
    rates: dict[str, list[float]] = {k: [] for k in settings}
    for _ in range(rounds):
        for k, (n, b) in settings.items():
            rates[k].append(child(env, agent, n, chunks, b, learner)["env_steps_per_s"])
    med = {k: statistics.median(r) for k, r in rates.items()}
    res = dict(
        env=env,
        agent=agent,
        learner=learner,
        preset="cpu",
        num_seeds=1,
        cpu_count=os.cpu_count(),
        env_steps_per_s_rounds=rates,
        env_steps_per_s=med,
        speedup=med[str(shards)] / med["1"],
    )
    if bound:
        res["speedup_without_collectives"] = med[f"{shards}-independent"] / med["1"]
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--env", default="breakout")
    ap.add_argument("--agent", default="lf")
    ap.add_argument("--learner", default="replay", choices=("replay", "pqn"))
    ap.add_argument("--shards", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--chunks", type=int, default=3)
    ap.add_argument("--bound", action="store_true", help="also the split without its collectives")
    ap.add_argument("--out", default="")
    ap.add_argument("--inner", type=int, default=0, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.inner:
        print(json.dumps(measure(a.env, a.agent, a.inner, a.chunks, a.bound, a.learner)))
        return 0
    res = run(a.env, a.agent, a.shards, a.rounds, a.chunks, a.bound, a.learner)
    print(json.dumps(res))
    if a.out:
        Path(a.out).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
