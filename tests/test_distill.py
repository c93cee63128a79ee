"""experiments.distill: the teacher's visits as recorded, the students fit fixed targets
with their own losses, the command's errors; end to end on a saved run in test_cli.py."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import distill
from lfjax import envs
from lfjax.config import ConfigError, make_config
from lfjax.learners.rollout import broadcast, q_batch
from lfjax.learners.trainer import make_trainer

TINY = dict(env="breakout", total_steps=3000, learning_starts=1000, num_envs=4, batch_size=16, buffer_size=2000)


def test_collect_records_the_teachers_states_and_its_q_there():
    trainer = make_trainer(make_config(agent="dqn", dqn_layers=(16,), **TINY))
    params = trainer.agent.init(jax.random.key(0))
    key = jax.random.key(1)
    data = distill.collect(trainer, params, num_envs=3, steps=40, epsilon=0.5, key=key)
    assert data.obs.shape == (120, trainer.env.obs_dim) and data.q.shape == (120, trainer.env.num_actions)
    first, _ = envs.reset(trainer.env, jax.random.split(key)[0], 3)
    np.testing.assert_array_equal(data.obs[:3], first)  # step 0 of each env, in env order
    q, _ = q_batch(trainer.agent, params, broadcast(trainer.agent.init_context(), 120), data.obs)
    # the acting head's Q of each visited state. Acting ran the net on 3 states at a time,
    # this on 120: the matmuls' blocking differs with the batch, and on some CPUs so does
    # the last bit (1.05e-6 relative seen, 2026-12-18); another state's Q is off by ~1e-1
    np.testing.assert_allclose(data.q, q[:, 0], rtol=1e-5, atol=1e-7)
    assert len({tuple(np.asarray(o)) for o in data.obs}) > 10  # the envs moved


@pytest.mark.parametrize("name", ["lf", "ad", "dqn", "dqn_minatar", "lf_skip"])
def test_a_student_fits_fixed_targets_with_its_own_losses(name):
    """Targets that depend on a few of the (binary) inputs: every head's error on the
    states it was fit on falls well below the fresh student's, with each of LF's and
    AD's cells fit by its own loss (no error crosses cells)."""
    teacher_cfg = make_config(agent="dqn", **TINY)
    cfg = distill.student_config(name, teacher_cfg, episodes=2)
    local = cfg.agent in ("lf", "ad")
    assert (cfg.forward_connections, cfg.recurrent) == ((False, False) if local else (True, False))
    trainer = make_trainer(make_config(cfg.to_dict(), **({"layers": (32, 16)} if local else {})))
    k_obs, k_w, k_fit = jax.random.split(jax.random.key(2), 3)
    d, a = trainer.env.obs_dim, trainer.env.num_actions
    obs = (jax.random.uniform(k_obs, (2000, d)) < 0.1).astype(jnp.float32)
    data = distill.Visits(obs, 1.0 + obs[:, :8] @ jax.random.normal(k_w, (8, a)))
    agent = trainer.agent
    before = distill.fit_scores(agent, trainer.heads, agent.init(jax.random.fold_in(k_fit, 0)), data)
    params, loss = distill.distil(agent, data, updates=400, batch=64, key=k_fit)
    after = distill.fit_scores(agent, trainer.heads, params, data)
    assert loss.shape == (400, agent.num_cells) and len(after["q_mse"]) == len(trainer.head_names)
    assert all(x < 0.5 * y for x, y in zip(after["q_mse"], before["q_mse"], strict=True)), (before, after)


@pytest.mark.parametrize(
    ("args", "msg"),
    [
        ([], "teacher=DIR is required"),
        (["teacher=x", "students=lf,pqn"], "students='lf,pqn': choose from lf,ad,dqn,dqn_ad,dqn_minatar,lf_skip"),
        (["teacher=x", "states=50", "envs=16"], "states=50: give at least 10 x envs"),
        (["teacher=x", "epsilon=2"], "epsilon=2.0: must be in"),
        (["teacher=x", "updates=0"], "updates=0: must be >= 1"),
        (["teacher=x", "teachr=y"], "unknown key 'teachr'"),
    ],
)
def test_bad_arguments_are_one_line_errors(args, msg):
    with pytest.raises(ConfigError, match=msg.replace("(", r"\(").replace("[", r"\[")):
        distill.parse(args)


def test_the_mlp_matched_to_ad_has_ads_parameter_count():
    from lfjax.agents.accounting import lf_accounting

    teacher_cfg = make_config(agent="dqn", **TINY)
    ad, mlp, lf = (make_trainer(distill.student_config(n, teacher_cfg, 2)).agent for n in ("ad", "dqn_ad", "dqn"))
    assert abs(mlp.num_params - ad.num_params) < 0.01 * ad.num_params
    assert mlp.num_params > 2 * lf.num_params  # the AD cell's own count, not LF's
    ad_cfg = distill.student_config("ad", teacher_cfg, 2)
    assert lf_accounting(ad_cfg, 400, 3).num_params == ad.num_params


def test_lf_skip_is_lf_whose_upper_cells_also_read_the_observation():
    teacher_cfg = make_config(agent="dqn", **TINY)
    lf, skip = (distill.student_config(n, teacher_cfg, 2).to_dict() for n in ("lf", "lf_skip"))
    assert skip.pop("input_skip") is True and lf.pop("input_skip") is False
    assert skip == lf
