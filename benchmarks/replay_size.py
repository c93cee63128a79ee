"""How the replay's size shows in the step time of a tiny-net run.

    python -m benchmarks.replay_size

A tiny LF net on Breakout (4 envs, an update every vectorised step), 1 and
16 seeds vmapped, replay of 8,000 and of the cpu preset's 200,000
transitions: env steps/s of one train chunk after warm-up and compile
(``benchmarks.timing.bench_train``). See benchmarks/NOTES.md for why the
size matters (XLA CPU copies the small replay leaves every block).
"""

from __future__ import annotations

import json

from benchmarks.timing import TINY_RUN, bench_train
from lfjax.config import make_config


def main() -> list[dict]:
    rows = []
    for buffer_size in (8_000, 200_000):
        r = {n: bench_train(make_config(dict(TINY_RUN, num_seeds=n, buffer_size=buffer_size))) for n in (1, 16)}
        rows.append(
            dict(
                buffer_size=buffer_size,
                steps_per_s_1_seed=r[1]["env_steps_per_s"],
                steps_per_s_16_seeds=r[16]["env_steps_per_s"],
                seed_speedup=r[16]["env_steps_per_s"] / r[1]["env_steps_per_s"],
            )
        )
        print(json.dumps(rows[-1]), flush=True)
    return rows


if __name__ == "__main__":
    main()
