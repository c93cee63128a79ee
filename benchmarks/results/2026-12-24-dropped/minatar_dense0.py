"""The MinAtar DQN's dense layer (1,024 -> 128, batch 32), forward and gradients, three ways.

Run from the repository root with lfjax installed: ``python benchmarks/results/2026-12-24-dropped/minatar_dense0.py``.
A: lfjax's dense kernel (what ``MinAtarQNet`` uses); B: plain ``x @ w`` by autodiff; C: the
weight stored transposed, ``[128, 1024]``. Also the forward alone in both weight layouts.
Each in a scan of 200 calls whose weight moves with the carry; three rounds.
"""

import time

import jax
import jax.numpy as jnp

from lfjax.kernels.dense import dense

B, D, N_OUT, N_IT = 32, 1024, 128, 200
x = jax.random.normal(jax.random.key(0), (B, D))
w = jax.random.normal(jax.random.key(1), (D, N_OUT)) * 0.03
wt = w.T.copy()
dzs = jax.random.normal(jax.random.key(2), (B, N_OUT))
TRANSPOSED = (((1,), (1,)), ((), ()))


def loss_a(w, x):
    return jnp.sum(jax.nn.relu(dense(x, w)) * dzs)


def loss_b(w, x):
    return jnp.sum(jax.nn.relu(x @ w) * dzs)


def loss_c(wt, x):
    return jnp.sum(jax.nn.relu(jax.lax.dot_general(x, wt, TRANSPOSED)) * dzs)


def grads_of(loss):
    g = jax.grad(loss, argnums=(0, 1))

    def run(w, x):
        def body(c, _):
            gw, gx = g(w + c, x)
            return c + 1e-30 * (gw[0, 0] + gx[0, 0]), None

        return jax.lax.scan(body, jnp.zeros(()), jnp.arange(N_IT))[0]

    return jax.jit(run)


def forward_of(f):
    def run(w, x):
        def body(c, _):
            return c + 1e-30 * f(w + c, x)[0, 0], None

        return jax.lax.scan(body, jnp.zeros(()), jnp.arange(N_IT))[0]

    return jax.jit(run)


forms = {
    "A dense kernel": (grads_of(loss_a), w),
    "B plain": (grads_of(loss_b), w),
    "C w stored [N,D]": (grads_of(loss_c), wt),
    "fwd only [D,N]": (forward_of(lambda w, x: x @ w), w),
    "fwd only [N,D]": (forward_of(lambda wt, x: jax.lax.dot_general(x, wt, TRANSPOSED)), wt),
}
for f, ww in forms.values():
    jax.block_until_ready(f(ww, x))
for _ in range(3):
    out = []
    for name, (f, ww) in forms.items():
        t = time.perf_counter()
        jax.block_until_ready(f(ww, x))
        out.append(f"{name}: {(time.perf_counter() - t) / N_IT * 1e6:.0f} us")
    print("; ".join(out))
