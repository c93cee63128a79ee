"""learner=pqn's targets read off the acting forwards against one forward over the
rollout's next states, in one sitting (:func:`lfjax.learners.pqn.next_state_q`).

    python -m benchmarks.pqn_targets_ab [--env breakout] [--rounds 5] [--agents ad,lf,dqn]

Each agent at PQN's MinAtar settings (one seed, 10M-step schedule), twice: as
the learner runs today, and with :func:`lfjax.learners.pqn.truncation_gathers`
made to give None, which is the whole forward over the T x E next states that
the learner ran before (the same targets up to float rounding,
``tests/test_pqn.py::test_next_state_q_is_the_forward_over_next_states``). Train chunks
timed in interleaved rounds whose order alternates; the median of each. Prints
one JSON line. Nothing else should run while it does.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from benchmarks.timing import train_timer
from lfjax.config import make_config
from lfjax.learners import pqn


def timer(cfg, whole_forward: bool):
    """A warmed-up train-chunk timer, compiled with or without the whole forward."""
    own = pqn.truncation_gathers
    if whole_forward:
        pqn.truncation_gathers = lambda static: None
    try:
        return train_timer(cfg)[1]
    finally:
        pqn.truncation_gathers = own


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser()
    ap.add_argument("--env", default="breakout")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--agents", default="ad,lf,dqn")
    args = ap.parse_args(argv)
    agents = args.agents.split(",")
    timers = []
    for agent in agents:
        cfg = make_config(dict(agent=agent, env=args.env, learner="pqn", progress=False, total_steps=10_000_000))
        timers += [(f"{agent} whole forward", timer(cfg, True)), (f"{agent} acting forwards", timer(cfg, False))]
    rates: dict[str, list[float]] = {name: [] for name, _ in timers}
    for i in range(args.rounds):
        for name, time_chunk in timers if i % 2 == 0 else timers[::-1]:
            rates[name].append(time_chunk())
    median = {name: round(float(np.median(r)), 1) for name, r in rates.items()}
    ratio = {a: round(median[f"{a} acting forwards"] / median[f"{a} whole forward"], 3) for a in agents}
    out = dict(env=args.env, rounds=args.rounds, env_steps_per_s=median, speedup=ratio, rounds_all=rates)
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
