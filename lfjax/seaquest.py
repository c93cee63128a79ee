"""MinAtar Seaquest with entity buffers sized to what the game can hold.

gymnax 1.0.1's ``MinSeaquest`` keeps every entity list (player bullets, enemy
bullets, fish, enemy subs, divers) in a 100-row buffer, and resolves bullet hits
with 100 x 100 pairwise tables. Vectorised over envs on a CPU that costs ~0.45
ms per env step, whatever the number of envs (about 2k env steps/s, against
~420k for Breakout), so Seaquest runs are bound by the game, not the agent.

:class:`CompactSeaquest` is the same game with each buffer sized by a bound on
how many of its entities can be alive at once under the default parameters.
Its transition, random draws and observation are gymnax's, step for step, and
``tests/test_seaquest.py`` checks that obs, reward, termination and every
buffer's live rows agree with gymnax's at the buffers' fullest.

The bounds (MinAtar's timings: enemies spawn every ``e_spawn_speed`` steps, a
value that ramps from 20 down to 1 as the player surfaces with divers; an
enemy moves one column every ``move_speed + 1`` steps, ``move_speed`` ramping
from 5 down to 2, and leaves the board after 10 moves):

- **fish and subs**, together: an enemy spawned while ``move_speed`` > 2 (the
  first 5 ramps, when ``e_spawn_speed`` >= 15) lives at most 60 steps, so at
  most 4 of those are alive; one spawned later lives at most 30 steps, one
  spawn per step at most, so at most 30 of those. 34 alive, 35 on the step of
  a spawn: 40 rows each.
- **enemy bullets**: a sub fires first 10 steps after its spawn and then every
  11 steps, and a bullet leaves the board within 10 steps, so each sub has at
  most one bullet alive, and the bullets alive were fired by subs alive 10
  steps before: at most 35. 40 rows.
- **player bullets**: one shot per 6 steps, each gone within 10: at most 3. 8 rows.
- **divers**: one spawn per 30 steps, each gone within 60: at most 3. 8 rows.

Nothing else depends on a buffer's length (inactive rows are masked out of
every test, hit and draw), so the game is gymnax's exactly while no buffer
fills, which the bounds rule out. Non-default timing parameters void the
bounds; :func:`lfjax.envs.make_env` uses this class only with gymnax's
defaults (``max_steps_in_episode`` aside, which plays no part in them).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from gymnax.environments.minatar.seaquest import EnvParams, EnvState, MinSeaquest

__all__ = ["CAPACITY", "CompactSeaquest", "timings_are_default"]

BOARD = 10
# Rows per buffer; the module docstring derives each bound.
CAPACITY = {"f_bullets": 8, "e_bullets": 40, "e_fish": 40, "e_subs": 40, "divers": 8}
# The EnvState field that counts each buffer's live rows.
_COUNT_FIELD = {
    "f_bullets": "f_bullet_count",
    "e_bullets": "e_bullet_count",
    "e_fish": "e_fish_count",
    "e_subs": "e_subs_count",
    "divers": "divers_count",
}
# The parameters the bounds above rest on.
_TIMINGS = (
    "ramping",
    "init_spawn_speed",
    "init_move_interval",
    "diver_spawn_speed",
    "shot_cool_down",
    "enemy_shot_interval",
    "diver_move_interval",
)


def timings_are_default(params: EnvParams) -> bool:
    """Whether ``params`` keep every timing that :data:`CAPACITY`'s bounds assume."""
    default = EnvParams()
    return all(getattr(params, f) == getattr(default, f) for f in _TIMINGS)


def _live(rows: jax.Array, count: jax.Array) -> jax.Array:
    """``[N] bool``: the first ``count`` rows of an ``[N, F]`` buffer are the live ones."""
    return jnp.arange(rows.shape[0]) < count


def _compact(rows: jax.Array, keep: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Kept rows moved to the front in their order, zeros after; and their count."""
    slot = jnp.maximum(jnp.cumsum(keep.astype(jnp.int32)) - 1, 0)
    packed = jnp.zeros_like(rows).at[slot].add(jnp.where(keep[:, None], rows, 0))
    return packed, jnp.sum(keep, dtype=jnp.int32)


def _push(rows: jax.Array, count: jax.Array, row: jax.Array, on: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Append ``row`` when ``on`` and a row is free."""
    cap = rows.shape[0]
    ok = on & (count < cap)
    at = jnp.minimum(count, cap - 1)
    return rows.at[at].set(jnp.where(ok, row, rows[at])), count + ok.astype(jnp.int32)


def _push_many(rows: jax.Array, count: jax.Array, new: jax.Array, on: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Append the rows of ``new`` (any length) where ``on``, in order, as many as fit."""
    cap = rows.shape[0]
    rank = jnp.cumsum(on.astype(jnp.int32)) - 1
    ok = on & (rank < jnp.maximum(cap - count, 0))
    at = jnp.minimum(count + jnp.maximum(rank, 0), cap - 1)
    return rows.at[at].add(jnp.where(ok[:, None], new, 0)), count + jnp.sum(ok, dtype=jnp.int32)


def _step_x(rows: jax.Array) -> jax.Array:
    """+1 for an entity heading right (column 2 set), -1 otherwise."""
    return jnp.where(rows[:, 2] != 0, 1, -1)


def _move_timed(rows: jax.Array, count: jax.Array, interval: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Fish, subs and divers: move when their timer (column 3) is 0, then drop those off the board."""
    live = _live(rows, count)
    go = live & (rows[:, 3] == 0)
    x = jnp.where(go, rows[:, 0] + _step_x(rows), rows[:, 0])
    timer = jnp.where(go, interval, jnp.maximum(rows[:, 3] - 1, 0))
    rows = rows.at[:, 0].set(x).at[:, 3].set(timer)
    return _compact(rows, live & (x >= 0) & (x < BOARD))


def _move_bullets(rows: jax.Array, count: jax.Array) -> tuple[jax.Array, jax.Array]:
    live = _live(rows, count)
    x = rows[:, 0] + _step_x(rows)
    rows = rows.at[:, 0].set(x)
    return _compact(rows, live & (x >= 0) & (x < BOARD))


def _at_sub(rows: jax.Array, count: jax.Array, state: EnvState) -> jax.Array:
    """Whether a live row sits on the player's sub."""
    return jnp.any(_live(rows, count) & (rows[:, 0] == state.sub_x) & (rows[:, 1] == state.sub_y))


def _hit(bullets, n_bullets, targets, n_targets):
    """Each live bullet takes the first live target on its cell; a target taken by
    several bullets keeps only the last of them, the others fly on. Returns both
    buffers without the hits, and the number of targets hit (the reward)."""
    b_live, t_live = _live(bullets, n_bullets), _live(targets, n_targets)
    same = jnp.all(bullets[:, None, :2] == targets[None, :, :2], axis=-1)
    meets = same & b_live[:, None] & t_live[None, :]
    first = jnp.argmax(meets, axis=1)
    b_any = jnp.any(meets, axis=1)
    b_idx, t_idx = jnp.arange(bullets.shape[0]), jnp.arange(targets.shape[0])
    taken = meets & (t_idx[None, :] == first[:, None])
    last = jnp.max(jnp.where(taken, b_idx[:, None], -1), axis=0)  # [targets]
    t_hit = last >= 0
    b_hit = b_any & (b_idx == last[first])
    bullets, n_bullets = _compact(bullets, b_live & ~b_hit)
    targets, n_targets = _compact(targets, t_live & ~t_hit)
    return bullets, n_bullets, targets, n_targets, jnp.sum(t_hit, dtype=jnp.float32)


def _rescue(live: jax.Array, on_sub: jax.Array, held: jax.Array) -> jax.Array:
    """Divers picked up: those on the sub, in buffer order, up to 6 held."""
    can = live & on_sub
    return can & (jnp.cumsum(can.astype(jnp.int32)) - 1 < jnp.maximum(6 - held, 0))


def _draw(obs, rows, count, channel: int, trail: bool):
    live = _live(rows, count).astype(jnp.float32)
    x = jnp.clip(rows[:, 0], 0, BOARD - 1)
    y = jnp.clip(rows[:, 1], 0, BOARD - 1)
    obs = obs.at[y, x, channel].max(live)
    if not trail:
        return obs
    back = rows[:, 0] - _step_x(rows)
    inside = ((back >= 0) & (back < BOARD)).astype(jnp.float32)
    return obs.at[y, jnp.clip(back, 0, BOARD - 1), 3].max(live * inside)


class CompactSeaquest(MinSeaquest):
    """gymnax's ``Seaquest-MinAtar`` with :data:`CAPACITY`-row entity buffers.

    Same API, params and ``EnvState`` fields as ``MinSeaquest``; only the buffers'
    lengths differ. Transitions follow MinAtar's order, as gymnax's do.
    """

    def step_env(self, key: jax.Array, state: EnvState, action: Any, params: EnvParams):
        key_enemy, key_diver = jax.random.split(key)
        state = self._spawn(key_enemy, key_diver, state, params)
        state = self._player(state, self.action_set[action], params)
        state, r_shot = self._player_bullets(state)
        state = self._divers(state, params)
        state, r_subs, end_subs = self._subs(state, params)
        state, end_bullets = self._enemy_bullets(state)
        state, r_fish, end_fish = self._fish(state)
        state, r_surface, end_timers = self._timers(state, params)
        state = state.replace(time=state.time + 1)
        done = self.is_terminal(state, params) | end_subs | end_bullets | end_fish | end_timers
        state = state.replace(terminal=done)
        reward = (r_shot + r_subs + r_fish + r_surface).astype(jnp.float32)
        return (
            jax.lax.stop_gradient(self.get_obs(state, params)),
            jax.lax.stop_gradient(state),
            reward,
            done,
            {"discount": self.discount(state, params)},
        )

    def _spawn(self, key_enemy, key_diver, state: EnvState, params: EnvParams) -> EnvState:
        k_kind, k_lane = jax.random.split(key_enemy)
        u = jax.random.uniform(k_kind, shape=(2,))
        rightward, is_sub = u[0] < 0.5, u[1] < (1.0 / 3.0)
        lane = jax.random.randint(k_lane, (), 1, 9)
        # No spawn into a lane with an enemy coming the other way.
        against = lambda rows, n: _live(rows, n) & (rows[:, 1] == lane) & (rows[:, 2] != rightward)  # noqa: E731
        due = state.e_spawn_timer == 0
        spawn = due & ~(
            jnp.any(against(state.e_subs, state.e_subs_count)) | jnp.any(against(state.e_fish, state.e_fish_count))
        )
        enemy = jnp.array([jnp.where(rightward, 0, 9), lane, rightward, state.move_speed, params.enemy_shot_interval])
        subs, n_subs = _push(state.e_subs, state.e_subs_count, enemy, spawn & is_sub)
        fish, n_fish = _push(state.e_fish, state.e_fish_count, enemy[:4], spawn & ~is_sub)

        k_dir, k_lane = jax.random.split(key_diver)
        d_right = jax.random.bernoulli(k_dir)
        d_lane = jax.random.randint(k_lane, (), 1, 9)
        diver = jnp.array([jnp.where(d_right, 0, 9), d_lane, d_right, params.diver_move_interval])
        d_due = state.d_spawn_timer == 0
        divers, n_divers = _push(state.divers, state.divers_count, diver, d_due)
        return state.replace(
            e_subs=subs,
            e_subs_count=n_subs,
            e_fish=fish,
            e_fish_count=n_fish,
            divers=divers,
            divers_count=n_divers,
            e_spawn_timer=jnp.where(due, state.e_spawn_speed, state.e_spawn_timer),
            d_spawn_timer=jnp.where(d_due, params.diver_spawn_speed, state.d_spawn_timer),
        )

    def _player(self, state: EnvState, action: jax.Array, params: EnvParams) -> EnvState:
        left, up, right, down, fire = (action == a for a in (1, 2, 3, 4, 5))
        x = jnp.where(left, jnp.maximum(0, state.sub_x - 1), state.sub_x)
        x = jnp.where(right, jnp.minimum(9, x + 1), x)
        y = jnp.where(up, jnp.maximum(0, state.sub_y - 1), state.sub_y)
        y = jnp.where(down, jnp.minimum(8, y + 1), y)
        facing = jnp.where(left, False, jnp.where(right, True, state.sub_or))
        shoot = fire & (state.shot_timer == 0)
        bullets, n = _push(state.f_bullets, state.f_bullet_count, jnp.array([x, y, facing]), shoot)
        return state.replace(
            sub_x=x,
            sub_y=y,
            sub_or=facing,
            f_bullets=bullets,
            f_bullet_count=n,
            shot_timer=jnp.where(shoot, params.shot_cool_down, state.shot_timer),
        )

    def _player_bullets(self, state: EnvState):
        b, nb = _move_bullets(state.f_bullets, state.f_bullet_count)
        b, nb, fish, n_fish, r_fish = _hit(b, nb, state.e_fish, state.e_fish_count)
        b, nb, subs, n_subs, r_subs = _hit(b, nb, state.e_subs, state.e_subs_count)
        state = state.replace(
            f_bullets=b, f_bullet_count=nb, e_fish=fish, e_fish_count=n_fish, e_subs=subs, e_subs_count=n_subs
        )
        return state, r_fish + r_subs

    def _divers(self, state: EnvState, params: EnvParams) -> EnvState:
        # Pick-ups before and after the divers move, as MinAtar checks both.
        def on_sub(rows):
            return (rows[:, 0] == state.sub_x) & (rows[:, 1] == state.sub_y)

        live = _live(state.divers, state.divers_count)
        took = _rescue(live, on_sub(state.divers), state.diver_count)
        divers, n = _compact(state.divers, live & ~took)
        held = state.diver_count + jnp.sum(took, dtype=jnp.int32)
        divers, n = _move_timed(divers, n, params.diver_move_interval)
        live = _live(divers, n)
        took = _rescue(live, on_sub(divers), held)
        divers, n = _compact(divers, live & ~took)
        held = jnp.minimum(6, held + jnp.sum(took, dtype=jnp.int32))
        return state.replace(divers=divers, divers_count=n, diver_count=held)

    def _subs(self, state: EnvState, params: EnvParams):
        end_before = _at_sub(state.e_subs, state.e_subs_count, state)
        subs, n = _move_timed(state.e_subs, state.e_subs_count, state.move_speed)
        end_after = _at_sub(subs, n, state)
        b, nb, subs, n, reward = _hit(state.f_bullets, state.f_bullet_count, subs, n)
        fires = _live(subs, n) & (subs[:, 4] == 0)
        subs = subs.at[:, 4].set(jnp.where(fires, params.enemy_shot_interval, jnp.maximum(subs[:, 4] - 1, 0)))
        shots, n_shots = _push_many(state.e_bullets, state.e_bullet_count, subs[:, :3], fires)
        state = state.replace(
            f_bullets=b, f_bullet_count=nb, e_subs=subs, e_subs_count=n, e_bullets=shots, e_bullet_count=n_shots
        )
        return state, reward, end_before | end_after

    def _enemy_bullets(self, state: EnvState):
        end_before = _at_sub(state.e_bullets, state.e_bullet_count, state)
        b, n = _move_bullets(state.e_bullets, state.e_bullet_count)
        return state.replace(e_bullets=b, e_bullet_count=n), end_before | _at_sub(b, n, state)

    def _fish(self, state: EnvState):
        end_before = _at_sub(state.e_fish, state.e_fish_count, state)
        fish, n = _move_timed(state.e_fish, state.e_fish_count, state.move_speed)
        end_after = _at_sub(fish, n, state)
        b, nb, fish, n, reward = _hit(state.f_bullets, state.f_bullet_count, fish, n)
        state = state.replace(f_bullets=b, f_bullet_count=nb, e_fish=fish, e_fish_count=n)
        return state, reward, end_before | end_after

    def _timers(self, state: EnvState, params: EnvParams):
        e_timer = jnp.maximum(state.e_spawn_timer - 1, 0)
        d_timer = jnp.maximum(state.d_spawn_timer - 1, 0)
        shot_timer = jnp.maximum(state.shot_timer - 1, 0)
        out_of_air = state.oxygen <= 0
        under = state.sub_y > 0
        surfacing = ~under & ~state.surface
        full = state.diver_count == 6
        no_divers = surfacing & (state.diver_count == 0)
        # Surfacing with 6 divers scores the oxygen left and empties the sub;
        # with fewer it costs one diver; with none it ends the game.
        r_surface = jnp.where(surfacing & full, state.oxygen * 10 // params.max_oxygen, 0)
        held = jnp.where(surfacing, jnp.where(full, -1, state.diver_count - 1), state.diver_count)
        oxygen = jnp.where(surfacing, params.max_oxygen, jnp.where(under, state.oxygen - 1, state.oxygen))
        ramp = params.ramping & surfacing & ((state.e_spawn_speed > 1) | (state.move_speed > 2))
        move_speed = jnp.where(
            ramp & (state.move_speed > 2) & (state.ramp_index % 2 == 1), state.move_speed - 1, state.move_speed
        )
        spawn_speed = jnp.where(ramp & (state.e_spawn_speed > 1), state.e_spawn_speed - 1, state.e_spawn_speed)
        state = state.replace(
            e_spawn_timer=e_timer,
            d_spawn_timer=d_timer,
            shot_timer=shot_timer,
            oxygen=oxygen,
            diver_count=held,
            surface=jnp.where(under, False, jnp.where(surfacing, True, state.surface)),
            e_spawn_speed=spawn_speed,
            move_speed=move_speed,
            ramp_index=state.ramp_index + ramp.astype(jnp.int32),
        )
        return state, r_surface.astype(jnp.float32), out_of_air | no_divers

    def reset_env(self, key: jax.Array, params: EnvParams):
        del key
        i32 = lambda v: jnp.array(v, dtype=jnp.int32)  # noqa: E731
        state = EnvState(
            oxygen=i32(params.max_oxygen),
            sub_x=i32(5),
            sub_y=i32(0),
            sub_or=jnp.array(False),
            f_bullet_count=i32(0),
            f_bullets=jnp.zeros((CAPACITY["f_bullets"], 3), jnp.int32),
            e_bullet_count=i32(0),
            e_bullets=jnp.zeros((CAPACITY["e_bullets"], 3), jnp.int32),
            e_fish_count=i32(0),
            e_fish=jnp.zeros((CAPACITY["e_fish"], 4), jnp.int32),
            e_subs_count=i32(0),
            e_subs=jnp.zeros((CAPACITY["e_subs"], 5), jnp.int32),
            diver_count=i32(0),
            divers_count=i32(0),
            divers=jnp.zeros((CAPACITY["divers"], 4), jnp.int32),
            e_spawn_speed=i32(params.init_spawn_speed),
            e_spawn_timer=i32(params.init_spawn_speed),
            d_spawn_timer=i32(params.diver_spawn_speed),
            move_speed=i32(params.init_move_interval),
            ramp_index=i32(0),
            shot_timer=i32(0),
            surface=jnp.array(True),
            time=i32(0),
            terminal=jnp.array(False),
        )
        return self.get_obs(state, params), state

    def get_obs(self, state: EnvState, params: EnvParams | None = None, key=None) -> jax.Array:
        del key
        params = self.default_params if params is None else params
        cols = jnp.arange(BOARD)
        obs = jnp.zeros(self.obs_shape, dtype=jnp.float32)
        obs = obs.at[state.sub_y, state.sub_x, 0].set(1)
        obs = obs.at[state.sub_y, jnp.where(state.sub_or, state.sub_x - 1, state.sub_x + 1), 1].set(1)
        air = cols < jnp.maximum(state.oxygen, 0) * 10 // params.max_oxygen
        held = (cols >= 9 - state.diver_count) & (cols < 9)
        obs = obs.at[9, :, 7].set(air).at[9, :, 8].set(held)
        obs = _draw(obs, state.f_bullets, state.f_bullet_count, 2, False)
        obs = _draw(obs, state.e_bullets, state.e_bullet_count, 4, False)
        obs = _draw(obs, state.e_fish, state.e_fish_count, 5, True)
        obs = _draw(obs, state.e_subs, state.e_subs_count, 6, True)
        return _draw(obs, state.divers, state.divers_count, 9, True)

    def state_space(self, params: EnvParams):
        space = super().state_space(params)
        count_box = type(space.spaces["f_bullet_count"])
        for name, rows in CAPACITY.items():
            width = space.spaces[name].shape[1]
            space.spaces[name] = type(space.spaces[name])(-1, BOARD, (rows, width))
            space.spaces[_COUNT_FIELD[name]] = count_box(rows + 1)
        return space
