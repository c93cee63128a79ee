"""Stored contexts against the current network's: the kernel by hand, and the measurement
on a run whose network stands still (its stored contexts are the current ones) against
one that learns."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import report, staleness
from lfjax import run as lfrun
from lfjax.agents import lf
from lfjax.agents.staleness import batch_drift, window_drift
from lfjax.kernels.network import Context, burn_in, init_network, network_step
from tests.helpers import tiny_cfg

K, OBS, ACTIONS = 8, 5, 3


@pytest.fixture(scope="module")
def net():
    # AD's cells read both contexts; at tiny widths (3) its top cell's h can be all zero
    spec = lf.net_spec(tiny_cfg(agent="ad", layers=(16, 8, 8)), OBS, ACTIONS)
    return spec, init_network(jax.random.key(0), spec, "cells"), jnp.full((spec.num_cells,), 1 / spec.num_cells)


def window(key, first_at=()):
    x = jax.random.normal(key, (K + 1, OBS))
    return x, jnp.zeros(K + 1, bool).at[jnp.asarray(first_at, int)].set(True)


def test_the_reference_itself_is_at_zero_and_twice_it_at_one(net):
    spec, params, act_w = net
    x, first = window(jax.random.key(1))
    ref = burn_in(params, spec, x[:-1], first[:-1]).h
    assert np.all(np.linalg.norm(ref, axis=-1) > 0.1)  # every cell's distance below is a ratio
    same = window_drift(params, spec, act_w, x, first, ref, burn_len=3)
    np.testing.assert_allclose(same.stored, 0.0, atol=1e-6)
    np.testing.assert_allclose(same.q_stored, 0.0, atol=1e-6)
    assert float(same.agree_stored) == 1.0
    q_ref = network_step(params, spec, Context(h=ref), x[-1]).q
    np.testing.assert_allclose(same.q_scale, jnp.mean(jnp.abs(q_ref), -1), rtol=1e-6)
    # ||2 h - h|| / ||h|| = 1 in every cell
    twice = window_drift(params, spec, act_w, x, first, 2 * ref, burn_len=3)
    np.testing.assert_allclose(twice.stored, 1.0, rtol=1e-5)
    # a burn-in of 3 of the 8 steps forgets the first 5: not the reference
    assert np.all(np.asarray(same.burn_in) > 1e-3)


def test_an_episode_start_inside_a_burn_in_makes_it_exact(net):
    spec, params, act_w = net
    x, first = window(jax.random.key(2), first_at=(K - 2,))  # within the last 3 steps before s_t
    noise = jax.random.normal(jax.random.key(3), (spec.num_cells, spec.w_max))
    d = window_drift(params, spec, act_w, x, first, noise, burn_len=3)
    np.testing.assert_allclose(d.burn_in, 0.0, atol=1e-6)
    np.testing.assert_allclose(d.half, 0.0, atol=1e-6)
    assert float(d.agree_burn_in) == 1.0
    assert np.all(np.asarray(d.stored) > 0.1)
    # s_t itself starts an episode: every context is zero, the stored one too
    x, first = window(jax.random.key(4), first_at=(K,))
    d = window_drift(params, spec, act_w, x, first, noise, burn_len=3)
    for v in (d.stored, d.burn_in, d.half, d.q_stored, d.q_burn_in):
        np.testing.assert_allclose(v, 0.0, atol=1e-6)


def test_batched_windows_equal_each_window_alone(net):
    spec, params, act_w = net
    keys = jax.random.split(jax.random.key(5), 4)
    xs, firsts = zip(*(window(k, first_at=(i,)) for i, k in enumerate(keys)), strict=True)
    hs = jax.random.normal(jax.random.key(6), (4, spec.num_cells, spec.w_max))
    batched = batch_drift(params, spec, act_w, jnp.stack(xs), jnp.stack(firsts), hs, 3)
    for i in range(4):
        alone = window_drift(params, spec, act_w, xs[i], firsts[i], hs[i], 3)
        for a, b in zip(jax.tree.leaves(alone), jax.tree.leaves(batched), strict=True):
            np.testing.assert_allclose(a, b[i], rtol=1e-5, atol=1e-6)


def test_a_burn_in_as_long_as_the_window_is_refused(net):
    spec, params, act_w = net
    x, first = window(jax.random.key(7))
    with pytest.raises(ValueError, match="burn_len=8"):
        window_drift(params, spec, act_w, x, first, jnp.zeros((spec.num_cells, spec.w_max)), burn_len=K)


def finished_run(out, **kw):
    cfg = tiny_cfg(agent="lf", num_seeds=2, checkpoint_every=1000, out=str(out), **kw)
    lfrun.run(cfg, out)
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("staleness")
    # lr 1e-9: the network never moves, so every stored context is the one it computes now
    return finished_run(root / "still", lr=1e-9), finished_run(root / "learning", lr=3e-3)


def test_a_network_that_stands_still_stored_the_contexts_it_computes_now(runs):
    still, learning = runs
    # CartPole's episodes under a near-random policy are mostly shorter than the 50-step
    # reference, so the reference is exact wherever an episode started inside it
    d_still, ages, reference = staleness.windows(still, count=256)
    assert reference == 50  # half the replay's 100 steps per env
    d_moving, _, _ = staleness.windows(learning, count=256)
    for run in range(2):
        still_d = np.median(d_still[run].stored)
        assert still_d < 1e-4, still_d
        assert float(np.mean(d_still[run].agree_stored)) > 0.99
        # with a learning network the stored contexts are another network's
        assert np.median(d_moving[run].stored) > 100 * max(still_d, 1e-6)
        assert ages[run].min() >= 0 and ages[run].max() < 100 - reference


def test_measure_writes_what_the_report_reads(runs):
    _, learning = runs
    result = staleness.measure(learning, count=128)
    saved = json.loads((learning / "staleness.json").read_text())
    assert saved == json.loads(json.dumps(result))
    assert [r["seed"] for r in saved["runs"]] == [0, 1]
    assert saved["reference_steps"] == 50 and saved["burn_in_steps"] == 10 and saved["windows"] == 128
    run0 = saved["runs"][0]
    assert len(run0["stored"]) == 3 and len(run0["by_age"]) == staleness.AGE_BINS
    assert sum(b["windows"] for b in run0["by_age"]) == 128
    ages = [b["age_updates"] for b in run0["by_age"]]
    assert ages == sorted(ages)  # newest quarter first
    rec = report.load_run(learning, "tiny", "cartpole", "ad")
    lines = report.staleness_section({("cartpole", "ad"): rec}, ["cartpole"])
    row = next(line for line in lines if line.startswith("| CartPole |"))
    assert f"{np.mean([r['agree_stored'] for r in saved['runs']]):.1%}" in row


def test_runs_without_stored_contexts_are_refused(tmp_path):
    out = finished_run(tmp_path / "burn", lr=1e-3, context="burn_in", total_steps=800)
    with pytest.raises(staleness.StalenessError, match="context=burn_in stores no context"):
        staleness.measure(out)
    assert staleness.main([str(out)]) == 2
    assert staleness.main([str(tmp_path / "nowhere")]) == 2  # one line, not a traceback
    assert staleness.main([str(out), "windows=0"]) == 2
