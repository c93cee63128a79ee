"""lfjax's Seaquest (smaller entity buffers) is gymnax's game, step for step.

Both envs play the same keys and actions; every observation, reward and
termination must agree, and so must every entity buffer's live rows (gymnax's
rows past lfjax's capacity must stay empty). The stressed runs start at the
fastest spawn rate the game ramps to and keep the sub at the surface, where
nothing can end the episode, so the enemy buffers fill to the game's bound.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import pytest
from gymnax.environments.minatar.seaquest import EnvParams, MinSeaquest

from lfjax import envs
from lfjax.seaquest import _COUNT_FIELD, CAPACITY, CompactSeaquest, timings_are_default

E = 32


def _play(env, key, steps: int, ramped: bool, at_surface: bool):
    params = env.default_params
    obs, state = jax.vmap(env.reset, (0, None))(jax.random.split(key, E), params)
    if ramped:  # 19 ramps: one enemy spawn attempt per step, enemies move every 3 steps
        state = state.replace(
            e_spawn_speed=jnp.ones_like(state.e_spawn_speed),
            move_speed=jnp.full_like(state.move_speed, 2),
            ramp_index=jnp.full_like(state.ramp_index, 19),
        )

    def body(state, k):
        k_act, k_env = jax.random.split(k)
        action = jax.random.randint(k_act, (E,), 0, 6)
        if at_surface:  # noop, left, right, fire: the sub never dives
            action = jnp.array([0, 1, 3, 5])[action % 4]
        obs, state, r, term, trunc, _ = jax.vmap(env.step, (0, 0, 0, None))(
            jax.random.split(k_env, E), state, action, params
        )
        return state, (obs, r, term, state)

    _, out = jax.lax.scan(body, state, jax.random.split(jax.random.fold_in(key, 1), steps))
    return out


@pytest.mark.parametrize(
    "ramped,at_surface,steps",
    [(False, False, 300), (True, False, 300), (True, True, 400)],
    ids=["from-reset", "ramped", "ramped-at-surface"],
)
def test_same_game_as_gymnax(ramped, at_surface, steps):
    key = jax.random.key(3)
    ref = jax.jit(lambda k: _play(MinSeaquest(), k, steps, ramped, at_surface))(key)
    new = jax.jit(lambda k: _play(CompactSeaquest(), k, steps, ramped, at_surface))(key)
    for what, a, b in zip(("obs", "reward", "terminated"), ref[:3], new[:3], strict=True):
        assert bool(jnp.all(a == b)), f"{what} differs from gymnax's Seaquest"
    ref_state, new_state = ref[3], new[3]
    for field in ref_state.__dataclass_fields__:
        a, b = getattr(ref_state, field), getattr(new_state, field)
        if field in CAPACITY:
            cap = CAPACITY[field]
            assert b.shape[-2] == cap
            assert bool(jnp.all(a[..., cap:, :] == 0)), f"gymnax's {field} outgrew lfjax's {cap} rows"
            assert bool(jnp.all(a[..., :cap, :] == b)), field
        else:
            assert bool(jnp.all(a == b)), field
    if at_surface:
        assert not bool(ref[2].any())  # the bound is tested on full episodes
        enemies = ref_state.e_fish_count + ref_state.e_subs_count
        assert int(enemies.max()) >= 20, "the stressed run should fill the enemy buffers (bound: 34)"
    else:
        assert int(ref[2].sum()) > E  # episodes end and reset inside the run
        assert float(ref[1].sum()) > 0


def test_counts_stay_below_capacity():
    """Every buffer keeps a free row (so gymnax's and lfjax's appends never differ)."""
    state = _play(CompactSeaquest(), jax.random.key(5), 400, True, True)[3]
    for buffer, cap in CAPACITY.items():
        assert int(getattr(state, _COUNT_FIELD[buffer]).max()) < cap, buffer


def test_make_env_uses_it_only_with_the_default_timings():
    assert isinstance(envs.make_env("seaquest").env._env._env, CompactSeaquest)
    assert timings_are_default(EnvParams(max_steps_in_episode=7))
    assert not timings_are_default(EnvParams(init_spawn_speed=5))
    spec = envs.make_env("seaquest", max_episode_steps=50)
    obs, state = envs.reset(spec, jax.random.key(0), 4)
    assert obs.shape == (4, spec.obs_dim) and state.env_state.e_fish.shape == (4, CAPACITY["e_fish"], 4)


def test_state_space_has_the_buffer_sizes():
    space = CompactSeaquest().state_space(EnvParams())
    for buffer, cap in CAPACITY.items():
        assert space.spaces[buffer].shape[0] == cap
        assert space.spaces[_COUNT_FIELD[buffer]].n == cap + 1


def test_a_checkpoint_with_gymnax_buffers_loads(tmp_path):
    """A Seaquest run checkpointed before lfjax.seaquest (gymnax's 100-row buffers)
    resumes: its live rows are kept, the empty rows past lfjax's are dropped."""
    from typing import Any, NamedTuple

    from lfjax.io import store

    class Host(NamedTuple):
        hyper: Any
        env_state: Any

    spec = envs.make_env("seaquest")
    _, state = envs.reset(spec, jax.random.key(0), 4)
    _, played = envs.step(spec, jax.random.key(1), state, jnp.full((4,), 5))[:2]
    host = jax.tree.map(lambda x: jnp.asarray(x), Host(hyper={"lr": jnp.ones(4)}, env_state=played))
    old_inner = played.env_state.replace(
        **{b: jnp.pad(getattr(played.env_state, b), ((0, 0), (0, 100 - cap), (0, 0))) for b, cap in CAPACITY.items()}
    )
    old = host._replace(env_state=played.replace(env_state=old_inner))
    (tmp_path / "checkpoint").mkdir()
    store.save_state(tmp_path, old, chunk=3)
    got, chunk = store.load_state(tmp_path, host)
    assert chunk == 3
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(host), strict=True):
        assert a.shape == b.shape and bool(jnp.all(a == b))

    # a buffer with a live row past lfjax's capacity is not cut: the load says it does not fit
    bad = old_inner.replace(e_fish=old_inner.e_fish.at[:, CAPACITY["e_fish"]].set(1))
    store.save_state(tmp_path, old._replace(env_state=played.replace(env_state=bad)), chunk=3)
    with pytest.raises(store.CheckpointError, match="does not fit"):
        store.load_state(tmp_path, host)
