"""The products LF's cells and the matched DQN make, alone, at 128 and 256 rows.

    python -m benchmarks.matmul_shapes [--rounds 5] [--reps 400]
    taskset -c 0 python -m benchmarks.matmul_shapes     # the same on one core

Asks two things of XLA CPU's matmul at the cpu preset's shapes (Breakout, batch
128): how fast each product runs, and whether stacking two batches into one
product of twice the rows (the online forwards over s_t and s_t+1 share their
weights) would buy anything. Each ``[M, K] x [K, N]`` product runs ``--reps``
times in a ``lax.scan`` whose every output is consumed, all shapes in interleaved
rounds; prints one JSON line: the median microseconds and GFLOP/s of each.
Run it under ``taskset -c 0`` to see which products XLA splits over both cores.
"""

from __future__ import annotations

import argparse
import json
import os

import jax
import jax.numpy as jnp

from benchmarks.timing import interleaved_medians

# (K, N): LF's cells at layers=[128, 64, 64] (cell 0's per-action heads, cell 1's
# input and heads) and the matched DQN's hidden layers, width 253
SHAPES = ((128, 384), (192, 64), (64, 192), (464, 128), (400, 253), (253, 253))
ROWS = (128, 256)


def scanned(m: int, k: int, n: int, reps: int):
    a = jax.random.normal(jax.random.key(0), (m, k))
    b = jax.random.normal(jax.random.key(1), (k, n))

    @jax.jit
    def run(a, b):
        def body(c, _):
            return c + 1e-9 * jnp.sum((a + c) @ b), None

        return jax.lax.scan(body, jnp.zeros(()), None, length=reps)[0]

    jax.block_until_ready(run(a, b))
    return lambda: jax.block_until_ready(run(a, b))


def measure(rounds: int, reps: int) -> list[dict]:
    shapes = [(m, k, n) for k, n in SHAPES for m in ROWS]
    med = interleaved_medians({s: scanned(*s, reps) for s in shapes}, rounds)
    rows = []
    for (m, k, n), secs in med.items():
        us = secs / reps * 1e6
        rows.append(dict(m=m, k=k, n=n, us=us, gflops=2 * m * k * n / us / 1e3))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--reps", type=int, default=400)
    a = ap.parse_args(argv)
    print(json.dumps(dict(cores=len(os.sched_getaffinity(0)), rows=measure(a.rounds, a.reps))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
