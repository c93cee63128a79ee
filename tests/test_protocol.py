"""The training protocol: the epsilon schedule and the paper's metric (training return)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lfjax.hyper import from_config
from lfjax.train import linear_epsilon, make_train, seed_keys, tail_return
from tests.helpers import tiny_cfg


def test_epsilon_anneal_starts_at_the_first_update():
    """The reference's schedule: eps_start until learning starts, then linear over
    eps_fraction x total_steps env steps, then eps_end."""
    cfg = tiny_cfg(eps_start=1.0, eps_end=0.1, eps_fraction=0.5, total_steps=2000)
    hyper = from_config(cfg)
    sched = jax.jit(linear_epsilon(2000, 400))
    got = [float(sched(jnp.int32(s), hyper)) for s in (0, 399, 400, 900, 1400, 1900)]
    # decay over 0.5 x 2000 = 1000 steps from step 400: half way at 900, floor at 1400
    np.testing.assert_allclose(got, [1.0, 1.0, 1.0, 0.55, 0.1, 0.1], rtol=1e-6)


def test_epsilon_without_anneal_is_start_then_floor():
    hyper = from_config(tiny_cfg(eps_start=1.0, eps_end=0.05, eps_fraction=0.0))
    sched = linear_epsilon(2000, 400)
    assert float(sched(jnp.int32(399), hyper)) == 1.0
    assert float(sched(jnp.int32(400), hyper)) == pytest.approx(0.05)


def test_training_run_holds_epsilon_through_the_warm_up():
    cfg = tiny_cfg(total_steps=2000, learning_starts=400, log_interval=200, eps_fraction=0.5)
    out = jax.jit(make_train(cfg))(seed_keys(0, 1)[0])
    eps = np.asarray(out.metrics.epsilon)
    steps = np.asarray(out.metrics.env_steps)
    assert steps[1] == 400  # two warm-up chunks of 200 steps
    np.testing.assert_array_equal(eps[:2], 1.0)  # no anneal while nothing is learnt
    # after warm-up: linear from step 400 over 1000 steps
    want = 1.0 + np.clip((steps - 400) / 1000, 0.0, 1.0) * (cfg.eps_end - 1.0)
    np.testing.assert_allclose(eps, want, rtol=1e-5)


def test_tail_return_weighs_episodes_not_chunks():
    episodes = np.array([[4, 0, 2, 3], [1, 1, 0, 0]])
    return_mean = np.array([[9.0, np.nan, 1.0, 2.0], [5.0, 7.0, np.nan, np.nan]])
    got = tail_return(episodes, return_mean, fraction=0.5)  # the last 2 of 4 chunks
    np.testing.assert_allclose(got[0], (2 * 1.0 + 3 * 2.0) / 5)
    assert np.isnan(got[1])  # no episode ended in the tail
    # the default fraction takes at least one chunk: here the last of 4
    np.testing.assert_allclose(tail_return(episodes, return_mean)[0], 2.0)
    # the jax version agrees
    np.testing.assert_allclose(tail_return(jnp.asarray(episodes), jnp.asarray(return_mean), 0.5)[0], got[0])


def test_presets_are_picked_by_task_family_and_overridden_by_keys():
    from lfjax.config import PRESET_OVERRIDES, make_config, preset_overrides
    from lfjax.env_names import env_family

    assert env_family("breakout") == "minatar" and env_family("Asterix-MinAtar") == "minatar"
    assert env_family("cartpole") == "classic" and env_family("MountainCar-v0") == "classic"
    classic = {g: make_config(env=g, agent="lf") for g in ("cartpole", "acrobot", "mountain_car")}
    minatar = {g: make_config(env=g, agent="lf") for g in ("breakout", "asterix", "seaquest")}
    # one set of values per family: every task of a family resolves to the same settings
    assert len({dataclasses_replace_env(c) for c in classic.values()}) == 1
    assert len({dataclasses_replace_env(c) for c in minatar.values()}) == 1
    assert classic["cartpole"].num_envs == preset_overrides("lf", "cpu", "classic")["num_envs"] != 16
    assert minatar["breakout"].num_envs == PRESET_OVERRIDES[("lf", "cpu")]["num_envs"] == 16
    assert classic["cartpole"].layer_norm and minatar["breakout"].layer_norm  # the stability fix, both families
    # classic control reads no temporal context (the published wiring stays on MinAtar and preset=paper)
    ad_classic, ad_minatar = make_config(env="acrobot", agent="ad"), make_config(env="breakout", agent="ad")
    assert not (classic["acrobot"].forward_connections or ad_classic.forward_connections or ad_classic.recurrent)
    assert minatar["breakout"].forward_connections and ad_minatar.forward_connections and ad_minatar.recurrent
    assert make_config(env="cartpole", agent="ad", preset="paper").recurrent
    assert make_config(env="cartpole", agent="lf", num_envs=8).num_envs == 8  # a key always wins
    assert make_config(env="cartpole", agent="lf", preset="paper").num_envs == 1  # the paper preset is not per family


def dataclasses_replace_env(cfg):
    import dataclasses

    return dataclasses.replace(cfg, env="-").to_json()
