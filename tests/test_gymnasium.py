"""``env=gymnasium:<id>`` (lfjax.host_env): Gymnasium envs stepped on the host by the same trainer.

CartPole-v1 and the space checks need only gymnasium (which gymnax brings);
LunarLander and the original MinAtar need the extra ``pip install -e ".[gymnasium]"``
and are skipped without it.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lfjax import envs, host_env
from lfjax.config import ConfigError, make_config

gym = pytest.importorskip("gymnasium", reason="gymnasium is not installed: pip install -e '.[gymnasium]'")
EXTRA = "the gymnasium extra is not installed: pip install -e '.[gymnasium]'"


def reference_vec(gid, seeds, **kw):
    """A Gymnasium vector env as a user would make it: autoreset in the same step, final obs in info."""
    from gymnasium.vector import AutoresetMode, SyncVectorEnv

    vec = SyncVectorEnv([lambda: gym.make(gid, **kw) for _ in seeds], autoreset_mode=AutoresetMode.SAME_STEP)
    obs, _ = vec.reset(seed=list(seeds))
    return vec, obs


def test_host_steps_are_gymnasium_steps():
    """Under jit(vmap) over 2 seeds: the same obs, rewards, terminated, truncated as
    Gymnasium, and next_obs the true final observation where an episode ended."""
    spec = envs.make_env("gymnasium:CartPole-v1", sticky_prob=0.0, max_episode_steps=12)
    keys = jax.random.split(jax.random.key(3), 2)
    obs0, handles = jax.jit(jax.vmap(lambda k: envs.reset(spec, k, 3)))(keys)
    step = jax.jit(jax.vmap(lambda h, a: envs.step(spec, jax.random.key(0), h, a)))
    # env 0 always pushes left (falls: terminated); envs 1, 2 alternate (survive: truncated at 12)
    actions = np.stack([np.array([0, t % 2, (t + 1) % 2]) for t in range(30)])
    refs = [
        reference_vec("CartPole-v1", host_env.env_seeds(jax.random.key_data(k), 3), max_episode_steps=12) for k in keys
    ]
    for s in range(2):
        np.testing.assert_array_equal(np.asarray(obs0[s]), refs[s][1].astype(np.float32))
    seen_term = seen_trunc = 0
    for a in actions:
        obs, handles, r, term, trunc, final = step(handles, jnp.asarray(np.stack([a, a]), jnp.int32))
        for s in range(2):
            o, rr, te, tr, info = refs[s][0].step(a)
            np.testing.assert_array_equal(np.asarray(obs[s]), o.astype(np.float32))
            np.testing.assert_array_equal(np.asarray(r[s]), rr.astype(np.float32))
            np.testing.assert_array_equal(np.asarray(term[s]), te)
            np.testing.assert_array_equal(np.asarray(trunc[s]), tr)
            for i in range(3):
                want = info["final_obs"][i] if (te | tr)[i] else o[i]
                np.testing.assert_array_equal(np.asarray(final[s, i]), np.asarray(want, np.float32))
                if (te | tr)[i]:  # the next episode's first obs is not what the replay stores
                    assert not np.array_equal(np.asarray(final[s, i]), np.asarray(obs[s, i]))
            seen_term += int(te.sum())
            seen_trunc += int(tr.sum())
    assert seen_term > 0 and seen_trunc > 0


def test_heads_sharing_a_reset_key_get_envs_of_their_own():
    """Evaluation resets once under a vmap over heads (one key): each head steps its
    own copy of those envs, from the same starts (common random numbers)."""
    spec = envs.make_env("gymnasium:CartPole-v1", sticky_prob=0.0)
    key = jax.random.key(5)

    def play(head_actions, key):  # as trainer.evaluate's run_head: reset, then steps
        obs, h = envs.reset(spec, key, 2)
        out = [obs]
        for t in range(head_actions.shape[0]):
            obs, h, *_ = envs.step(spec, key, h, head_actions[t])
            out.append(obs)
        return jnp.stack(out)

    acts = np.random.default_rng(0).integers(0, 2, (3, 6, 2))  # [heads, T, E]
    acts[1] = acts[0]  # heads 0 and 1 act alike: they must see the same episode
    got = np.asarray(jax.jit(jax.vmap(play, in_axes=(0, None)))(jnp.asarray(acts, jnp.int32), key))
    seeds = host_env.env_seeds(jax.random.key_data(key), 2)
    for h in range(3):
        vec, o = reference_vec("CartPole-v1", seeds)
        want = [o] + [vec.step(acts[h, t])[0] for t in range(6)]
        np.testing.assert_array_equal(got[h], np.stack(want).astype(np.float32))
    np.testing.assert_array_equal(got[0], got[1])
    assert not np.array_equal(got[0], got[2])


BAD = [
    ("gymnasium:Pendulum-v1", "lfjax needs a Discrete action space"),
    ("gymnasium:FrozenLake-v1", "lfjax needs a Box"),
    ("gymnasium:NoSuchEnv-v0", "env=gymnasium:NoSuchEnv-v0: Environment `NoSuchEnv` doesn't exist"),
    ("gymnasium:", "give a Gymnasium id after 'gymnasium:'"),
]


@pytest.mark.parametrize("env,msg", BAD, ids=[e for e, _ in BAD])
def test_bad_env_is_one_line(env, msg, capsys, tmp_path):
    from lfjax.run import run_cli

    assert run_cli([f"env={env}", f"out={tmp_path / 'o'}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and msg in err[0], err


def test_checkpointed_host_envs_resume_exactly(tmp_path):
    """The trainer's chunks on host envs: continuing from a saved state and its pickled
    envs gives the same metrics and parameters, bit for bit, as going on."""
    from lfjax.learners.trainer import make_trainer, seed_batched, seed_keys

    cfg = make_config(
        env="gymnasium:CartPole-v1",
        total_steps=480,
        learning_starts=96,
        log_interval=96,
        num_envs=4,
        layers=(4,),
        batch_size=8,
        buffer_size=400,
        eval_per_cell=False,
        progress=False,
    )
    t = make_trainer(cfg)
    fns = seed_batched(t)
    ts = fns.init(seed_keys(0, 2))
    ts, _ = fns.train_chunk(ts, 0)  # (not the warm-up chunk: one compilation fewer; the update samples what is there)
    host = jax.device_get(ts._replace(key=jax.random.key_data(ts.key)))
    host_env.save_host_envs(tmp_path, 1, host.env_state)

    def go_on(ts):
        rows = []
        for c in (1, 2):
            ts, m = fns.train_chunk(ts, c)
            rows.append(jax.device_get(m))
        return rows, jax.device_get(ts.params)

    def restore():
        return jax.tree.map(jnp.asarray, host)._replace(key=jax.random.wrap_key_data(jnp.asarray(host.key)))

    want_rows, want_params = go_on(ts)
    host_env.load_host_envs(tmp_path, cfg.env, 1)  # back to the envs as they were after chunk 0
    got_rows, got_params = go_on(restore())
    for a, b in zip(jax.tree.leaves((got_rows, got_params)), jax.tree.leaves((want_rows, want_params)), strict=True):
        np.testing.assert_array_equal(a, b)
    assert np.nansum(want_rows[-1].episodes) > 0
    with pytest.raises(ConfigError, match="is missing"):
        host_env.load_host_envs(tmp_path, cfg.env, 2)


def test_lunar_lander_spec_and_its_checkpoint_refused(tmp_path):
    pytest.importorskip("Box2D", reason=EXTRA)
    spec = envs.make_env("gymnasium:LunarLander-v3")
    assert (spec.obs_dim, spec.num_actions, spec.minatar) == (8, 4, False)
    assert make_config(env="gymnasium:LunarLander-v3").num_envs == 4  # the classic-control preset
    obs, handles = spec.env._host_reset(np.zeros((1, 2), np.uint32), num_envs=2)
    assert obs.shape == (1, 2, 8)
    # Box2D's world does not survive pickling: such a run's checkpoint says so and resume refuses it
    host_env.save_host_envs(tmp_path, 3, handles)
    with pytest.raises(ConfigError, match="cannot resume exactly: its host envs a restored copy fails to step"):
        host_env.load_host_envs(tmp_path, "gymnasium:LunarLander-v3", 3)


def test_original_minatar_spec():
    pytest.importorskip("minatar", reason=EXTRA)
    spec = envs.make_env("gymnasium:MinAtar/Breakout-v1", sticky_prob=0.1)
    assert spec.obs_shape == (10, 10, 4) and spec.obs_dim == 400 and spec.num_actions == 3
    assert spec.minatar and spec.obs_dtype == jnp.uint8
    cfg = make_config(env="gymnasium:MinAtar/Breakout-v1")
    assert cfg.num_envs == 16 and cfg.layers == (128, 64, 64)  # the MinAtar preset
    obs, handles = spec.env._host_reset(np.zeros((1, 2), np.uint32), num_envs=2)
    assert set(np.unique(obs)) <= {0.0, 1.0}
    o, r, te, tr, final = spec.env._host_step(handles, np.zeros((1, 2), np.int64))
    assert o.shape == (1, 2, 400) and r.dtype == np.float32


def test_lunar_lander_in_the_classic_experiment_starts_over_where_it_cannot_resume(tmp_path, capsys):
    """``lunar_lander`` is the classic experiment's fourth task, by its short name; a sitting
    stopped after a checkpoint cannot resume (Box2D), so the next sitting trains it from scratch."""
    pytest.importorskip("Box2D", reason=EXTRA)
    import json

    from experiments import run as exprun

    argv = ["classic", "budget=tiny", f"root={tmp_path}", "progress=false", "games=lunar_lander", "agents=lf"]
    assert exprun.main(argv) == 0
    out = tmp_path / "runs" / "tiny" / "lunar_lander-lf"
    saved = json.loads((out / "config.json").read_text())
    assert (saved["env"], saved["num_envs"], saved["total_steps"]) == ("lunar_lander", 4, 3000)
    assert host_env.why_not_resumable(out / "checkpoint") == "a restored copy fails to step (AssertionError)"
    (out / "summary.json").unlink()
    (out / "checkpoint" / "state.msgpack").write_bytes(b"the state of a stopped sitting")
    capsys.readouterr()
    assert exprun.main(argv) == 0
    assert "lunar_lander-lf (tiny) cannot resume (its host envs a restored copy fails" in capsys.readouterr().out
    assert (out / "summary.json").is_file() and not (out / "checkpoint" / "state.msgpack").exists()
