"""AD's per-sample attention weights: ``lfjax.kernels.cells.head_weights`` against the einsum.

    python -m benchmarks.head_weights [--batch 128] [--rounds 5] [--reps 200]

An AD cell's weights ``W[a, w] = sum_h z2[h, a] z1[h, w]`` are one tiny product per
sample. As ``jnp.einsum("...ha,...hw->...aw")`` XLA CPU runs them as a batched dot;
``head_weights`` computes the same sum as a broadcast product over the heads, with
the einsums kept for its backward. This times both at AD's cpu-preset shapes (8
heads; Breakout's 3 actions at the cells' 64 and 48 units, Seaquest's 18 at 48):
the forward alone (what the acting step and the targets' forwards run) and forward
plus backward through a tanh, each in a ``lax.scan`` of ``--reps`` calls, in
interleaved rounds. Prints one JSON line: the median microseconds per call of each
form and einsum / head_weights.
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp

from benchmarks.timing import interleaved_medians
from lfjax.kernels.cells import head_weights

SHAPES = ((3, 64), (3, 48), (18, 48))  # (actions, units); 8 heads
HEADS = 8


def einsum_weights(z2, z1):
    return jnp.einsum("...ha,...hw->...aw", z2, z1)


def scanned(fn, z2, z1, g, reps: int, grad: bool):
    """``reps`` calls of ``fn`` (or of its gradient through a tanh) in one program, every
    output consumed so that none is pruned."""

    def call(z2, z1):
        if not grad:
            return jnp.sum(fn(z2, z1))
        d2, d1 = jax.grad(lambda a, b: jnp.sum(jnp.tanh(fn(a, b)) * g), argnums=(0, 1))(z2, z1)
        return jnp.sum(d2) + jnp.sum(d1)

    @jax.jit
    def run(z2, z1):
        def body(c, _):
            return c + 1e-9 * call(z2 + c, z1), None

        return jax.lax.scan(body, jnp.zeros((), z2.dtype), None, length=reps)[0]

    jax.block_until_ready(run(z2, z1))
    return lambda: jax.block_until_ready(run(z2, z1))


def measure(batch: int, rounds: int, reps: int) -> list[dict]:
    rows = []
    for a, w in SHAPES:
        k2, k1, kg = jax.random.split(jax.random.key(0), 3)
        z2 = jax.random.normal(k2, (batch, HEADS, a))
        z1 = jax.random.normal(k1, (batch, HEADS, w))
        g = jax.random.normal(kg, (batch, a, w))
        for grad in (False, True):
            fns = {
                n: scanned(f, z2, z1, g, reps, grad)
                for n, f in (("einsum", einsum_weights), ("head_weights", head_weights))
            }
            med = {n: s / reps * 1e6 for n, s in interleaved_medians(fns, rounds).items()}
            rows.append(
                dict(
                    actions=a,
                    units=w,
                    **{"pass": "forward+backward" if grad else "forward"},
                    einsum_us=med["einsum"],
                    head_weights_us=med["head_weights"],
                    speedup=med["einsum"] / med["head_weights"],
                )
            )
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--reps", type=int, default=200)
    a = ap.parse_args(argv)
    print(json.dumps(dict(batch=a.batch, heads=HEADS, rows=measure(a.batch, a.rounds, a.reps))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
