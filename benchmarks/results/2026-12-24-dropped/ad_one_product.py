"""AD's three products over a cell's input as one (session 39, dropped).

An AD cell multiplies its input u by w_in, w_z1 and w_z2: three products sharing u
(forward) and three weight gradients sharing u^T. Here the three weights are stored as
one ``[D_in, W + H*W + H*A]`` matrix, multiplied once and sliced, against
``lfjax.kernels.cells.cell_apply``, at the three cells' shapes of the MinAtar cpu preset
on Seaquest (batch 128): the gradient of a loss on (h, q), and the forward alone. The
gradients agree exactly. Run with nothing else on the cores:
``python benchmarks/results/2026-12-24-dropped/ad_one_product.py``.
"""

import time

import jax
import jax.numpy as jnp

from lfjax.kernels.cells import CellSpec, cell_apply, head_weights, init_cell, layer_norm, standardise_rows
from lfjax.kernels.dense import dense

B = 128


def one_product_apply(p, u, spec):
    w_units = p["b_in"].shape[0]
    n_h, n_a = spec.num_heads, spec.num_actions
    zz = dense(u, p["w_u"])
    h = jax.nn.relu(zz[..., :w_units] + p["b_in"])
    h = layer_norm(h, jnp.ones((w_units,)), p["ln_scale"], p["ln_bias"])
    z1 = zz[..., w_units : w_units + n_h * w_units].reshape(*u.shape[:-1], n_h, w_units)
    z2 = zz[..., w_units + n_h * w_units :].reshape(*u.shape[:-1], n_h, n_a)
    w = jnp.tanh(standardise_rows(head_weights(z2, z1), jnp.ones((w_units,))))
    return h, jnp.einsum("...aw,...w->...a", w, h)


def bench(f, *args, n=200):
    jax.block_until_ready(f(*args))
    best = float("inf")
    for _ in range(5):
        t = time.perf_counter()
        for _ in range(n):
            out = f(*args)
        jax.block_until_ready(out)
        best = min(best, (time.perf_counter() - t) / n * 1e6)
    return best


def main():
    spec = CellSpec(num_actions=6, attention="ad", layer_norm=True)
    g = jax.random.normal(jax.random.key(2), (B, 6))
    for d_in, width in ((1112, 64), (1160, 48), (1096, 48)):
        p = init_cell(jax.random.key(0), d_in, width, spec)
        u = (jax.random.uniform(jax.random.key(1), (B, d_in)) < 0.05).astype(jnp.float32)
        pa = {k: v for k, v in p.items() if k not in ("w_in", "w_z1", "w_z2")}
        pa["w_u"] = jnp.concatenate([p["w_in"], p["w_z1"].reshape(d_in, -1), p["w_z2"].reshape(d_in, -1)], 1)

        def loss(p, u):
            h, q = cell_apply(p, u, spec)
            return jnp.sum(q * g) + jnp.sum(h)

        def loss_one(p, u):
            h, q = one_product_apply(p, u, spec)
            return jnp.sum(q * g) + jnp.sum(h)

        f0, f1 = jax.jit(jax.grad(loss)), jax.jit(jax.grad(loss_one))
        err = float(jnp.max(jnp.abs(f1(pa, u)["w_u"][:, :width] - f0(p, u)["w_in"])))
        print(f"d_in {d_in} width {width}: w_in gradient max difference {err}")
        for _ in range(2):
            print(f"  gradient: three products {bench(f0, p, u):.0f} us, one product {bench(f1, pa, u):.0f} us")
        a0 = jax.jit(lambda p, u: cell_apply(p, u, spec))
        a1 = jax.jit(lambda p, u: one_product_apply(p, u, spec))
        print(f"  forward: three products {bench(a0, p, u):.0f} us, one product {bench(a1, pa, u):.0f} us")


if __name__ == "__main__":
    main()
