"""An experiment's seeds on one CPU device against one forced host device per seed.

    python -m benchmarks.seed_devices [--env breakout] [--agent lf] [--learner replay] [--seeds 3] [--chunks 3]

The experiments run their seeds vmapped in one process (``num_seeds=3``). On
one XLA CPU device that program runs as one stream of ops, and most of the
cpu preset's ops are too small for XLA's intra-op threads, so a 2-core
machine runs them on about one core. With forced host devices
(``XLA_FLAGS=--xla_force_host_platform_device_count=N``) lfjax shards the run axis over N devices, and XLA runs
the N shards' programs side by side. This times the cpu preset's train
chunks (after warm-up and compile) at ``devices=1`` and at one device per
seed, one child process per device count (a process's device count is
fixed when XLA starts), one after the other, and prints one JSON line:
env steps per second of all seeds, and the ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from benchmarks.timing import child_json, timed_chunks
from lfjax.config import make_config


def measure(env: str, agent: str, learner: str, seeds: int, devices: int, chunks: int) -> dict:
    cfg = make_config(
        env=env, agent=agent, learner=learner, preset="cpu", num_seeds=seeds, devices=devices, progress=False
    )
    return dict(devices=devices, **timed_chunks(cfg, chunks))


def child(env: str, agent: str, learner: str, seeds: int, devices: int, chunks: int) -> dict:
    args = ["--inner", str(devices), "--env", env, "--agent", agent, "--learner", learner]
    args += ["--seeds", str(seeds), "--chunks", str(chunks)]
    return child_json("benchmarks.seed_devices", args, devices)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--env", default="breakout")
    ap.add_argument("--agent", default="lf")
    ap.add_argument("--learner", default="replay")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--chunks", type=int, default=3)
    ap.add_argument("--inner", type=int, default=0, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.inner:
        print(json.dumps(measure(a.env, a.agent, a.learner, a.seeds, a.inner, a.chunks)))
        return 0
    print(json.dumps(run(a.env, a.agent, a.learner, a.seeds, a.chunks)))
    return 0


def run(env: str, agent: str, learner: str, seeds: int, chunks: int) -> dict:
    """Both device counts, one after the other: the JSON this prints."""
    rows = [child(env, agent, learner, seeds, d, chunks) for d in (1, seeds)]
    return dict(
        env=env,
        agent=agent,
        learner=learner,
        seeds=seeds,
        cpu_count=os.cpu_count(),
        rows=rows,
        speedup=rows[1]["env_steps_per_s"] / rows[0]["env_steps_per_s"],
    )


if __name__ == "__main__":
    sys.exit(main())
