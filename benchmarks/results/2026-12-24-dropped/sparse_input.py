"""MinAtar's binary observations as a gather of the rows they select, against the dense product.

Run from the repository root: ``python benchmarks/results/2026-12-24-dropped/sparse_input.py``.
AD's cell-0 z1 product at Seaquest's shapes (batch 128, 1,000 inputs, 8 heads x 64 units):
``x @ w`` and its weight gradient ``x^T dz``, against ``sum_k w[idx_k]`` over the (at most 64)
ones of each row and a scatter-add of ``dz`` into those rows. Each in a scan of 50 calls
whose weight moves with the carry (so XLA cannot hoist the product out of the loop).
"""

import time

import jax
import jax.numpy as jnp
import numpy as np

B, D, W, K, N = 128, 1000, 512, 64, 50
x = (jax.random.uniform(jax.random.key(0), (B, D)) < 0.03).astype(jnp.float32)
w = jax.random.normal(jax.random.key(1), (D, W))
dz = jax.random.normal(jax.random.key(2), (B, W))
idx = jnp.argsort(-x, axis=1)[:, :K]  # each row's ones first
val = jnp.take_along_axis(x, idx, 1)


def loop(f):
    def run(*a):
        def body(c, _):
            return c + f(*a[:-1], a[-1] + c).sum() * 1e-30, None

        return jax.lax.scan(body, jnp.zeros(()), jnp.arange(N))[0]

    return jax.jit(run)


def scatter_grad(idx, val, dz):
    rows = (val[..., None] * dz[:, None, :]).reshape(-1, W)
    return jnp.zeros((D, W)).at[idx.reshape(-1)].add(rows)


forms = [
    ("dense fwd", loop(lambda x, w: x @ w), (x, w)),
    ("gather einsum", loop(lambda idx, val, w: jnp.einsum("bk,bkw->bw", val, w[idx])), (idx, val, w)),
    ("gather sum", loop(lambda idx, val, w: (w[idx] * val[..., None]).sum(1)), (idx, val, w)),
    ("dense grad", loop(lambda x, dz: x.T @ dz), (x, dz)),
    ("scatter grad", loop(scatter_grad), (idx, val, dz)),
]
print("max |dense - gather|", float(jnp.abs(x @ w - jnp.einsum("bk,bkw->bw", val, w[idx])).max()))
for name, f, a in forms:
    jax.block_until_ready(f(*a))
    ts = []
    for _ in range(5):
        t = time.perf_counter()
        jax.block_until_ready(f(*a))
        ts.append((time.perf_counter() - t) / N)
    print(f"{name}: {np.median(ts) * 1e6:.0f} us")
