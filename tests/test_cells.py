"""Cell kernels against hand-computed values, with and without jit; padding is inert."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lfjax.kernels.cells import CellSpec, cell_apply, init_cell, pad_cell, unpad_cell

U = jnp.array([1.0, -1.0])
W_IN = jnp.array([[1.0, 0.0], [0.5, 1.0]])
B_IN = jnp.array([0.0, 0.5])
# u @ W_in + b = [0.5, -0.5]  ->  h = relu = [0.5, 0]


def lf_params():
    return {
        "w_in": W_IN,
        "b_in": B_IN,
        # [W_in, A, W_out]: W_q^0 = I, W_q^1 = [[0, 2], [1, 0]] (row = output unit)
        "w_q": jnp.array([[[1.0, 0.0], [0.0, 1.0]], [[0.0, 1.0], [2.0, 0.0]]]),
        "b_q": jnp.array([[0.0, 0.0], [0.1, 0.0]]),
    }


def ad_params(layer_norm):
    p = {
        "w_in": W_IN,
        "b_in": B_IN,
        "w_z1": jnp.array([[[1.0, 2.0]], [[0.0, 0.0]]]),  # [D_in, H=1, W]: z1 = [1, 2]
        "w_z2": jnp.array([[[1.0, -1.0]], [[0.0, 0.0]]]),  # [D_in, H=1, A]: z2 = [1, -1]
    }
    if layer_norm:
        p["ln_scale"] = jnp.ones(2)
        p["ln_bias"] = jnp.zeros(2)
    return p


@pytest.mark.parametrize("jit", [False, True])
def test_lf_cell_hand_values(jit):
    spec = CellSpec(num_actions=2, attention="lf")

    def f(p, u):
        return cell_apply(p, u, spec)

    f = jax.jit(f) if jit else f
    h, q = f(lf_params(), U)
    np.testing.assert_allclose(h, [0.5, 0.0], atol=1e-7)
    # a=0: W_q h = [0.5, 0] -> tanh -> [0.46212, 0]; <., h> = 0.23106
    # a=1: W_q h + b = [0.1, 0.5] -> tanh -> [0.09967, 0.46212]; <., h> = 0.04983
    np.testing.assert_allclose(q, [0.2310585786, 0.0498339973], atol=1e-6)


@pytest.mark.parametrize("jit", [False, True])
def test_ad_cell_hand_values(jit):
    spec = CellSpec(num_actions=2, attention="ad", num_heads=1)

    def f(p, u):
        return cell_apply(p, u, spec)

    f = jax.jit(f) if jit else f
    h, q = f(ad_params(False), U)
    np.testing.assert_allclose(h, [0.5, 0.0], atol=1e-7)
    # W = z2^T z1 = [[1, 2], [-1, -2]]; rows standardised -> [[-1, 1], [1, -1]];
    # tanh(1) = 0.761594; Q = W h = [-0.380797, 0.380797]
    np.testing.assert_allclose(q, [-0.380797, 0.380797], atol=1e-5)


@pytest.mark.parametrize("jit", [False, True])
def test_ad_cell_layer_norm_hand_values(jit):
    spec = CellSpec(num_actions=2, attention="ad", num_heads=1, layer_norm=True)

    def f(p, u):
        return cell_apply(p, u, spec)

    f = jax.jit(f) if jit else f
    h, q = f(ad_params(True), U)
    # LN([0.5, 0]): mean 0.25, var 0.0625 -> [1, -1] (eps 1e-6)
    np.testing.assert_allclose(h, [1.0, -1.0], atol=1e-4)
    # Q = tanh(+-1) . [1, -1] = [-1.523188, 1.523188]
    np.testing.assert_allclose(q, [-1.523188, 1.523188], atol=1e-4)


def test_scaled_q_hand_values():
    # the LF hand case above, divided by sqrt(W) = sqrt(2)
    h, q = cell_apply(lf_params(), U, CellSpec(num_actions=2, attention="lf", scaled_q=True))
    np.testing.assert_allclose(h, [0.5, 0.0], atol=1e-7)
    np.testing.assert_allclose(q, np.array([0.2310585786, 0.0498339973]) / np.sqrt(2.0), atol=1e-6)


@pytest.mark.parametrize("attention", ["lf", "ad"])
def test_q_scale_multiplies_by_exp_of_its_parameter_padded_or_not(attention):
    d_in, w = 5, 4
    spec = CellSpec(num_actions=3, attention=attention, layer_norm=True, num_heads=2, q_scale=True)
    p = init_cell(jax.random.key(3), d_in, w, spec)
    assert p["q_log_scale"].shape == () and float(p["q_log_scale"]) == 0.0  # a fresh cell: unchanged Q
    p = jax.tree.map(lambda x: x + 0.1, p)
    p["q_log_scale"] = jnp.log(jnp.float32(3.0))
    u = jax.random.normal(jax.random.key(4), (d_in,))
    _, q = cell_apply(p, u, spec)
    plain = {k: v for k, v in p.items() if k != "q_log_scale"}
    _, q_plain = cell_apply(plain, u, spec._replace(q_scale=False))
    np.testing.assert_allclose(q, 3.0 * q_plain, rtol=1e-5)
    pp = pad_cell(p, 9, 7)
    assert unpad_cell(pp, d_in, w).keys() == p.keys()
    _, qp = cell_apply(pp, jnp.pad(u, (0, 4)), spec, jnp.array([1.0] * w + [0.0] * 3))
    np.testing.assert_allclose(qp, q, rtol=1e-5, atol=1e-6)
    # d Q_a / d s = Q_a: the scale learns from the cell's own TD error like any weight
    g = jax.grad(lambda s: cell_apply(dict(p, q_log_scale=s), u, spec)[1][0])(p["q_log_scale"])
    np.testing.assert_allclose(g, q[0], rtol=1e-5)


@pytest.mark.parametrize("attention", ["lf", "ad"])
def test_scaled_q_divides_by_the_real_width_when_padded(attention):
    d_in, w = 5, 4
    spec = CellSpec(num_actions=3, attention=attention, layer_norm=True, num_heads=2, scaled_q=True)
    p = jax.tree.map(lambda x: x + 0.1, init_cell(jax.random.key(3), d_in, w, spec))
    u = jax.random.normal(jax.random.key(4), (d_in,))
    _, q = cell_apply(p, u, spec)
    _, q_plain = cell_apply(p, u, spec._replace(scaled_q=False))
    np.testing.assert_allclose(q, q_plain / 2.0, rtol=1e-5)
    _, qp = cell_apply(pad_cell(p, 9, 7), jnp.pad(u, (0, 4)), spec, jnp.array([1.0] * w + [0.0] * 3))
    np.testing.assert_allclose(qp, q, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("width", [64, 128])
def test_a_fresh_layer_norm_cell_spreads_q_by_sqrt_width_unless_scaled(width):
    """The overestimate behind the Asterix runaway (FINDINGS s.1): LayerNorm gives every
    unit unit variance, so a fresh cell's Q differs across actions by ~0.5 sqrt(W), and
    max_a Q(s', a) starts that far above the mean; scaled_q brings it to ~0.5 at any width."""
    x = (jax.random.uniform(jax.random.key(5), (512, 400)) < 0.03).astype(jnp.float32)  # sparse, like MinAtar

    def spread(spec):
        p = init_cell(jax.random.key(6), 400, width, spec)
        q = jax.vmap(lambda u: cell_apply(p, u, spec)[1])(x)
        return float(jnp.mean(jnp.std(q, axis=1)))

    ln = CellSpec(num_actions=5, layer_norm=True)
    assert 0.35 * np.sqrt(width) < spread(ln) < 0.7 * np.sqrt(width)
    assert spread(ln._replace(scaled_q=True)) < 0.7
    assert spread(CellSpec(num_actions=5)) < 0.5  # the seed's cell without LayerNorm: small too


@pytest.mark.parametrize(
    "spec",
    [
        CellSpec(num_actions=3, attention="lf"),
        CellSpec(num_actions=3, attention="ad", layer_norm=True, num_heads=4),
    ],
)
def test_padding_is_inert(spec):
    d_in, w = 5, 4
    p = init_cell(jax.random.key(1), d_in, w, spec)
    p = jax.tree.map(lambda x: x + 0.1, p)  # nonzero biases too
    u = jax.random.normal(jax.random.key(2), (d_in,))
    h, q = cell_apply(p, u, spec)
    pp = pad_cell(p, 9, 7)
    mask = jnp.array([1.0] * w + [0.0] * 3)
    hp, qp = cell_apply(pp, jnp.pad(u, (0, 4)), spec, mask)
    np.testing.assert_allclose(hp[:w], h, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(hp[w:], 0.0)
    np.testing.assert_allclose(qp, q, rtol=1e-5, atol=1e-6)
    # and padded weights get exactly zero gradient
    g = jax.grad(lambda p: cell_apply(p, jnp.pad(u, (0, 4)), spec, mask)[1].sum())(pp)
    np.testing.assert_array_equal(g["w_in"][d_in:], 0.0)
    np.testing.assert_array_equal(g["w_in"][:, w:], 0.0)


@pytest.mark.parametrize("layer_norm", [False, True])
def test_forward_in_time_loop_is_bounded_only_with_layer_norm(layer_norm):
    """The LF divergence's mechanism (experiments/SWEEPS.md, stability): cell l reads
    h_{t-1}^{l+1}, whose input holds h_t^l, so the stack is a recurrent loop through
    time; with unnormalised relu activations its gain compounds over an episode.
    LayerNorm (scale 1, bias 0) bounds every cell's ||h_t^l|| by sqrt(W_l) at every
    step, whatever the weights; without it, weights of gain > 1 grow h geometrically."""
    from lfjax.kernels.network import NetSpec, init_network, network_step, zero_context

    spec = NetSpec(widths=(16, 8, 8), obs_dim=5, cell=CellSpec(num_actions=3, layer_norm=layer_norm), forward=True)
    params = init_network(jax.random.key(1), spec)
    params = dict(params, w_in=params["w_in"] * 4.0)  # a loop gain above 1
    x = jnp.abs(jax.random.normal(jax.random.key(2), (5,)))

    def step(ctx, _):
        out = network_step(params, spec, ctx, x)
        return type(ctx)(h=out.h), jnp.linalg.norm(out.h, axis=-1)

    _, norms = jax.lax.scan(step, zero_context(spec), None, length=40)  # [T, L]
    norms = np.asarray(norms)
    if layer_norm:
        bound = np.sqrt(np.asarray(spec.widths, np.float32)) + 1e-4
        assert (norms <= bound).all(), norms.max(0)
    else:
        # the same weights, no normalisation: within a few dozen steps it reaches 1e3x its first step
        assert norms.max() > 1e3 * norms[0].max()


def test_input_row_scale_by_hand():
    """Cell 0 of an AD-wired stack reads [x (5), h_{t-1}^1 (8), h_{t-1}^0 (16)]: 29 rows."""
    from lfjax.kernels.network import NetSpec, input_row_scale

    base = dict(widths=(16, 8, 8), obs_dim=5, cell=CellSpec(num_actions=3), recurrent=True)
    np.testing.assert_array_equal(input_row_scale(NetSpec(**base), 0), np.ones(29))
    zero = input_row_scale(NetSpec(**base, context_init="zero"), 0)
    np.testing.assert_allclose(zero[:5], np.sqrt(29 / 5), rtol=1e-6)
    np.testing.assert_array_equal(zero[5:], 0.0)
    block = input_row_scale(NetSpec(**base, context_init="block"), 0)
    # variance 1/(3 d_b) per row: each block's rows together carry a third of it
    np.testing.assert_allclose(np.square(block / np.sqrt(29))[:5].sum(), 1 / 3, rtol=1e-6)
    np.testing.assert_allclose(np.square(block / np.sqrt(29))[5:13].sum(), 1 / 3, rtol=1e-6)
    np.testing.assert_allclose(np.square(block / np.sqrt(29))[13:].sum(), 1 / 3, rtol=1e-6)
    # the top cell without recurrence has no context: nothing to scale
    top = NetSpec(**dict(base, recurrent=False), context_init="zero")
    np.testing.assert_array_equal(input_row_scale(top, 2), np.ones(8))


@pytest.mark.parametrize("attention", ["lf", "ad"])
def test_zero_context_init_starts_as_the_context_free_net(attention):
    """context_init=zero: a fresh net's outputs do not depend on the context, and the
    context rows still get a gradient (so the net can learn to read the past)."""
    from lfjax.kernels.network import Context, NetSpec, init_network, network_step

    cell = CellSpec(num_actions=3, attention=attention, layer_norm=True)
    spec = NetSpec(widths=(16, 8, 8), obs_dim=5, cell=cell, recurrent=True, input_skip=True, context_init="zero")
    params = init_network(jax.random.key(3), spec)
    x = jax.random.normal(jax.random.key(4), (5,))
    ctx_a = Context(h=jnp.zeros((3, 16)))
    ctx_b = Context(h=jax.random.normal(jax.random.key(5), (3, 16)))
    step = jax.jit(lambda p, ctx: network_step(p, spec, ctx, x))  # one compile, not op by op
    out_a, out_b = step(params, ctx_a), step(params, ctx_b)
    np.testing.assert_allclose(out_a.q, out_b.q, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(out_a.h, out_b.h, rtol=1e-6, atol=1e-6)
    g = jax.jit(jax.grad(lambda p: step(p, ctx_b).q[0].sum()))(params)
    # cell 0's rows for h_{t-1}^1 (5:13) and h_{t-1}^0 (13:29) are zero but learn
    assert np.abs(np.asarray(g["w_in"][0, 5:29])).sum() > 0
    np.testing.assert_array_equal(np.asarray(params["w_in"][0, 5:29]), 0.0)


@pytest.mark.parametrize("batch", [(), (7,), (3, 5)])
def test_dense_equals_the_plain_matmul_with_its_gradients(batch):
    from lfjax.kernels.dense import dense

    x = jax.random.normal(jax.random.key(0), (*batch, 6))
    w = jax.random.normal(jax.random.key(1), (6, 4))
    ct = jax.random.normal(jax.random.key(2), (*batch, 4))
    out, vjp = jax.vjp(dense, x, w)
    ref, vjp_ref = jax.vjp(lambda a, b: a @ b, x, w)
    np.testing.assert_allclose(out, ref, rtol=1e-6, atol=1e-6)
    for g, g_ref in zip(jax.jit(vjp)(ct), vjp_ref(ct), strict=True):
        assert g.shape == g_ref.shape
        np.testing.assert_allclose(g, g_ref, rtol=1e-5, atol=1e-5)


def test_dense_on_bfloat16_operands_is_the_rounded_product_summed_in_float32():
    from lfjax.kernels.dense import dense

    x = jax.random.normal(jax.random.key(0), (3, 5, 6))
    w = jax.random.normal(jax.random.key(1), (6, 4))
    ct = jax.random.normal(jax.random.key(2), (3, 5, 4))

    def rounded(a):  # the value bfloat16 holds, as float64 for the reference sums
        return np.asarray(jnp.asarray(a).astype(jnp.bfloat16).astype(jnp.float32), np.float64)

    out, vjp = jax.vjp(lambda a, b: dense(a, b, "bfloat16"), x, w)
    dx, dw = jax.jit(vjp)(ct)
    assert out.dtype == dx.dtype == dw.dtype == jnp.float32
    np.testing.assert_allclose(out, rounded(x) @ rounded(w), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(dx, rounded(ct) @ rounded(w).T, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(dw, rounded(x).reshape(-1, 6).T @ rounded(ct).reshape(-1, 4), rtol=1e-6, atol=1e-6)
    # and it is not the float32 product: the rounding is there
    assert np.abs(np.asarray(out) - np.asarray(x @ w)).max() > 1e-3


@pytest.mark.parametrize("batch", [(), (7,), (3, 5)])
@pytest.mark.parametrize("padded", [False, True])
def test_layer_norm_equals_its_autodiff_reference_with_its_gradients(batch, padded):
    from lfjax.kernels.cells import layer_norm, layer_norm_reference

    k = jax.random.split(jax.random.key(0), 4)
    mask = jnp.array([1.0, 1.0, 1.0, 1.0, 0.0, 0.0]) if padded else jnp.ones(6)
    # a relu output, as in the cell: some units exactly 0; padded units 0
    h = jax.nn.relu(jax.random.normal(k[0], (*batch, 6))) * mask
    scale, bias = jax.random.normal(k[1], (6,)), jax.random.normal(k[2], (6,))
    ct = jax.random.normal(k[3], (*batch, 6)) * mask  # the cell masks h after the norm

    def f(fn):
        return jax.vjp(lambda a, s, b: fn(a, mask, s, b), h, scale, bias)

    (out, vjp), (ref, vjp_ref) = f(layer_norm), f(layer_norm_reference)
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-5)
    for g, g_ref in zip(jax.jit(vjp)(ct), vjp_ref(ct), strict=True):
        assert g.shape == g_ref.shape
        np.testing.assert_allclose(g, g_ref, rtol=1e-4, atol=1e-4)
    # by hand: LN([0.5, 0]) = [1, -1] (mean 0.25, var 0.0625); d/dscale = ct * x_hat
    two = jnp.array([0.5, 0.0])
    y, vjp2 = jax.vjp(lambda s: layer_norm(two, jnp.ones(2), s, jnp.zeros(2)), jnp.ones(2))
    np.testing.assert_allclose(y, [1.0, -1.0], atol=1e-4)
    np.testing.assert_allclose(vjp2(jnp.array([2.0, 3.0]))[0], [2.0, -3.0], atol=1e-3)


@pytest.mark.parametrize("batch", [(), (5,), (2, 3)])
def test_head_weights_equal_the_einsum_with_their_gradients(batch):
    from lfjax.kernels.cells import head_weights

    k = jax.random.split(jax.random.key(1), 3)
    z2, z1 = jax.random.normal(k[0], (*batch, 8, 3)), jax.random.normal(k[1], (*batch, 8, 5))
    ct = jax.random.normal(k[2], (*batch, 3, 5))

    def ref(a, b):
        return jnp.einsum("...ha,...hw->...aw", a, b)

    (out, vjp), (want, vjp_ref) = jax.vjp(head_weights, z2, z1), jax.vjp(ref, z2, z1)
    assert out.shape == (*batch, 3, 5)
    np.testing.assert_allclose(out, want, rtol=1e-5, atol=1e-5)
    for g, g_ref in zip(jax.jit(vjp)(ct), vjp_ref(ct), strict=True):
        assert g.shape == g_ref.shape
        np.testing.assert_allclose(g, g_ref, rtol=1e-5, atol=1e-5)
    # by hand, two heads: W[a, w] = z2[0, a] z1[0, w] + z2[1, a] z1[1, w]
    a, b = jnp.array([[1.0], [2.0]]), jnp.array([[3.0, 4.0], [5.0, 6.0]])
    np.testing.assert_allclose(head_weights(a, b), [[13.0, 16.0]])
    # under vmap (the layer axis, the seeds) it is the same function
    np.testing.assert_allclose(jax.vmap(head_weights)(z2[None], z1[None])[0], want, rtol=1e-5, atol=1e-5)


def test_the_kernels_operand_dtypes_are_the_configs_choices():
    from lfjax.config import CHOICES
    from lfjax.kernels.dense import OPERAND_DTYPES

    assert CHOICES["matmul_dtype"] == OPERAND_DTYPES
