"""How XLA CPU treats a loop-carried buffer that is both read and written in place.

    python -m benchmarks.read_write_order

A ``lax.scan`` carries a [2000, 4, 400] uint8 buffer (3.2 MB, a small replay's
``obs`` leaf); each step writes one slot and reads 32 random rows, in one of
three orders. For each: how many whole-buffer copies the optimised HLO holds
and the time per step. Why it matters: the replay (lfjax/kernels/replay.py) must not be
copied per block; see benchmarks/NOTES.md.
"""

from __future__ import annotations

import json
import time

import jax
import jax.numpy as jnp

T, E, D, STEPS = 2000, 4, 400, 100


def make(order: str):
    def read(buf, t):
        rows = jax.random.randint(jax.random.key(0), (32,), 0, T) + t % 7
        return buf[rows % T, 0].astype(jnp.float32).sum()

    def write(buf, t):
        return jax.lax.dynamic_update_index_in_dim(buf, jnp.full((E, D), t, jnp.uint8), t % T, 0)

    def body(c, t):
        buf, acc = c
        if order == "write_then_read":
            buf = write(buf, t)
            acc = acc + read(buf, t)
        elif order == "read_then_write":
            acc = acc + read(buf, t)
            buf = write(buf, t)
        else:  # the read in a loop of its own (as the harness's updates are)
            buf = write(buf, t)
            acc = jax.lax.scan(lambda a, k: (a + read(buf, k), None), acc, t + jnp.arange(2))[0]
        return (buf, acc), None

    return jax.jit(lambda buf: jax.lax.scan(body, (buf, jnp.float32(0)), jnp.arange(STEPS))[0], donate_argnums=0)


def main() -> list[dict]:
    rows = []
    for order in ("write_then_read", "read_then_write", "write_then_read_in_nested_loop"):
        f = make(order)
        hlo = f.lower(jax.ShapeDtypeStruct((T, E, D), jnp.uint8)).compile().as_text()
        copies = sum(1 for line in hlo.splitlines() if " copy(" in line and f"[{T},{E},{D}]" in line)
        buf = jnp.zeros((T, E, D), jnp.uint8)
        buf, acc = f(buf)
        jax.block_until_ready(acc)
        t0 = time.perf_counter()
        for _ in range(20):
            buf, acc = f(buf)
        jax.block_until_ready(acc)
        us = (time.perf_counter() - t0) / 20 / STEPS * 1e6
        rows.append(dict(order=order, buffer_copies_in_hlo=copies, us_per_step=round(us, 1)))
        print(json.dumps(rows[-1]), flush=True)
    return rows


if __name__ == "__main__":
    main()
