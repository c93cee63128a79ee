"""Seaquest on lfjax's entity buffers (:mod:`lfjax.seaquest`) against gymnax's, in one sitting.

    python -m benchmarks.seaquest_ab [--rounds 3] [--envs 16,128] [--train pqn,replay] [--out FILE]

Two kinds of row, each timed with both games in interleaved rounds whose order
alternates; the median of each:

- the env alone: uniform random actions, built as runs build it
  (:func:`lfjax.envs.make_env`: sticky actions, flattened obs), at each
  ``--envs`` count;
- whole training of ``agent=lf`` on Seaquest: ``learner=pqn`` at its MinAtar
  settings and the replay learner at the cpu preset (train chunks of the CLI's
  driver, compile and warm-up apart).

The two games are the same step for step (``tests/test_seaquest.py``), so the
rows differ only in speed. Prints one JSON line; ``--out`` also writes it.
Nothing else should run while it does.
"""

from __future__ import annotations

import argparse
import json
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from gymnax.environments.minatar.seaquest import MinSeaquest

from benchmarks.timing import bench_env_alone, train_timer
from lfjax import envs
from lfjax.config import make_config

GAMES = ("gymnax", "lfjax")


@contextmanager
def game(which: str):
    """``make_env("seaquest")`` builds gymnax's ``MinSeaquest`` inside ``game("gymnax")``."""
    own = envs.CompactSeaquest
    if which == "gymnax":
        envs.CompactSeaquest = MinSeaquest
    try:
        yield
    finally:
        envs.CompactSeaquest = own


def env_timer(which: str, num_envs: int, steps: int):
    def time_it() -> float:
        with game(which):
            return bench_env_alone("seaquest", num_envs=num_envs, steps=steps)["env_steps_per_s"]

    return time_it


def training_cfg(learner: str):
    if learner == "pqn":  # 4 rollouts of 128 envs x 32 steps per timed chunk
        return make_config(
            dict(agent="lf", env="seaquest", learner="pqn", progress=False, total_steps=10_000_000, log_interval=16_384)
        )
    return make_config(dict(agent="lf", env="seaquest", progress=False, log_interval=8_000))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--envs", default="16,128", help="env counts of the env-alone rows")
    ap.add_argument("--steps", type=int, default=256, help="vectorised steps per env-alone timing")
    ap.add_argument("--train", default="pqn,replay", help="learners of the training rows ('' for none)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    timers = []
    for n in [int(x) for x in args.envs.split(",") if x]:
        timers += [(f"env alone, {n} envs, {g}", env_timer(g, n, args.steps)) for g in GAMES]
    for learner in [x for x in args.train.split(",") if x]:
        for g in GAMES:
            with game(g):  # the env is built when the timer compiles
                timers.append((f"lf {learner} training, {g}", train_timer(training_cfg(learner))[1]))
    rates: dict[str, list[float]] = {name: [] for name, _ in timers}
    for i in range(args.rounds):
        for name, time_it in timers if i % 2 == 0 else timers[::-1]:
            rates[name].append(time_it())
    median = {name: round(float(np.median(r)), 1) for name, r in rates.items()}
    rows = sorted({name.rsplit(", ", 1)[0] for name in median})
    speedup = {row: round(median[f"{row}, lfjax"] / median[f"{row}, gymnax"], 2) for row in rows}
    out = dict(rounds=args.rounds, env_steps_per_s=median, speedup=speedup, rounds_all=rates)
    print(json.dumps(out))
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    return out


if __name__ == "__main__":
    main()
