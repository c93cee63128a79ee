"""``env=gymnasium:<id>``: Gymnasium environments stepped on the host.

The second acting driver. The trainer is the same code as for gymnax (its
jitted chunks, act, update, replay, update schedule, evaluation): only
:func:`lfjax.envs.reset` and :func:`lfjax.envs.step` differ. Here they are
``jax.experimental.io_callback`` calls into a ``gymnasium.vector.SyncVectorEnv``
of ``num_envs`` envs held by this process, so the jitted ``lax.scan`` of a
chunk stops at every vectorised step to let the host step the envs. The JAX
side of the env state is a handle (an int32) naming that vector env.

- Vmapped seeds: ``vmap`` of an (unordered) ``io_callback`` is a ``lax.map``,
  one host call per seed per step, each to the seed's own vector env:
  ``num_envs x num_seeds`` host envs, stepped one after the other on one core.
  Evaluation makes its own (``eval_episodes`` envs per head and seed).
- Seeds: a vector env is reset once, each env with a seed drawn from the
  run's key (``numpy.random.SeedSequence`` of the key's data); after that the
  envs' own generators go on (Gymnasium's autoreset does not reseed).
- Autoreset ``SAME_STEP``: a step that ends an episode returns the next
  episode's first observation, and the true final observation, which is what
  the replay stores as ``next_obs`` (``info["final_obs"]``); the TD target
  masks with ``terminated`` only. The env's own time limit (``TimeLimit``) is
  truncation; ``max_episode_steps=N`` replaces it.
- Observations: a ``Box`` space, flattened; stored as uint8 when its dtype
  is bool or uint8 (MinAtar), else float32. Actions: ``Discrete`` only.
- Sticky actions: MinAtar's own (``sticky_action_prob=sticky_prob``, as the
  original MinAtar protocol); any other env gets Gymnasium's ``StickyAction``
  wrapper when ``sticky_prob > 0``, as the gymnax path wraps every env.
- Checkpoints: the host envs are pickled beside ``state.msgpack``
  (``checkpoint/host_envs-<chunk>.pkl``), so that a resume continues them exactly.
  Envs whose pickled copy does not step (Box2D's LunarLander) are marked as
  such, and resume refuses that run with one line.
"""

from __future__ import annotations

import os
import pickle
import threading
from functools import partial
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from lfjax.env_names import GYMNASIUM_PREFIX
from lfjax.errors import ConfigError

INSTALL_HINT = 'pip install -e ".[gymnasium]"'


def gym_id(name: str) -> str:
    """``gymnasium:LunarLander-v3`` -> ``LunarLander-v3``; :class:`ConfigError` if empty."""
    gid = name[len(GYMNASIUM_PREFIX) :].strip()
    if not gid:
        raise ConfigError(f"env={name!r}: give a Gymnasium id after 'gymnasium:', e.g. env=gymnasium:LunarLander-v3")
    return gid


def is_minatar_id(gid: str) -> bool:
    return gid.startswith("MinAtar/")


def _gymnasium(gid: str):
    try:
        import gymnasium
    except ImportError:
        raise ConfigError(f"env=gymnasium:{gid} needs gymnasium: {INSTALL_HINT}") from None
    if is_minatar_id(gid):
        try:
            from minatar.gym import register_envs
        except ImportError:
            raise ConfigError(f"env=gymnasium:{gid} needs the minatar package: {INSTALL_HINT}") from None
        if gid not in gymnasium.registry:
            register_envs()
    return gymnasium


def make_single(gid: str, sticky_prob: float, max_episode_steps: int):
    """One Gymnasium env under lfjax's protocol (sticky actions, episode cap)."""
    gymnasium = _gymnasium(gid)
    kwargs: dict[str, Any] = {}
    if max_episode_steps > 0:
        kwargs["max_episode_steps"] = max_episode_steps
    if is_minatar_id(gid):
        kwargs["sticky_action_prob"] = sticky_prob
    try:
        env = gymnasium.make(gid, **kwargs)
    except ImportError as e:  # e.g. Box2D for LunarLander
        raise ConfigError(f"env=gymnasium:{gid}: {e} ({INSTALL_HINT})") from None
    except gymnasium.error.Error as e:
        raise ConfigError(f"env=gymnasium:{gid}: {e}") from None
    if sticky_prob > 0 and not is_minatar_id(gid):
        env = gymnasium.wrappers.StickyAction(env, repeat_action_probability=sticky_prob)
    return env


# ---------------------------------------------------------------------------
# The host side: this process's vector envs, by handle
# ---------------------------------------------------------------------------

_LOCK = threading.Lock()
_ENVS: dict[int, Any] = {}  # handle -> gymnasium.vector.SyncVectorEnv
_FORKS: dict[tuple, Any] = {}  # (handle, index where it was broadcast) -> its fork
_NEXT = [0]


def _register(vec) -> int:
    with _LOCK:
        h = _NEXT[0]
        _NEXT[0] += 1
        _ENVS[h] = vec
    return h


def _flat(obs, n: int) -> np.ndarray:
    return np.asarray(obs).reshape(n, -1).astype(np.float32)


def env_seeds(key_data, num_envs: int) -> list[int]:
    """The reset seeds of a vector env from a JAX key's data."""
    return [int(s) for s in np.random.SeedSequence([int(x) for x in np.ravel(key_data)]).generate_state(num_envs)]


class GymnasiumEnv(NamedTuple):
    """What :class:`lfjax.envs.EnvSpec` holds as ``env`` for a Gymnasium id."""

    gid: str
    sticky_prob: float
    max_episode_steps: int
    obs_dim: int
    action_start: int  # Discrete(n, start): actions are start..start+n-1

    # -- host callbacks, over any leading batch shape B (vmapped seeds, heads) --
    def _new_vec(self, seeds):
        from gymnasium.vector import AutoresetMode, SyncVectorEnv

        _gymnasium(self.gid)
        fns = [partial(make_single, self.gid, self.sticky_prob, self.max_episode_steps)] * len(seeds)
        vec = SyncVectorEnv(fns, autoreset_mode=AutoresetMode.SAME_STEP)
        obs, _ = vec.reset(seed=list(seeds))
        vec.lfjax_seeds = tuple(seeds)  # a fork of it starts from the same states
        return vec, _flat(obs, len(seeds))

    def _host_reset(self, key_data, num_envs: int):
        """``key_data [*B, 2]`` -> obs ``[*B, E, D]``, handles ``[*B]``: a vector env per key."""
        key_data = np.asarray(key_data)
        batch = key_data.shape[:-1]
        obs = np.zeros(batch + (num_envs, self.obs_dim), np.float32)
        handles = np.zeros(batch, np.int32)
        for idx in np.ndindex(*batch):
            vec, obs[idx] = self._new_vec(env_seeds(key_data[idx], num_envs))
            handles[idx] = _register(vec)
        return obs, handles

    def _env_at(self, handle, idx, broadcast_dims):
        """The vector env of batch element ``idx``. Where the handle was broadcast
        (one reset under a vmap, as evaluation's heads share the reset key), each
        element gets its own fork of it, reset with the same seeds, so that every
        head plays the same episodes' starts (as gymnax's same-key resets do)."""
        h = int(handle[tuple(0 if d in broadcast_dims else i for d, i in enumerate(idx))])
        fork = tuple(idx[d] for d in broadcast_dims)
        if not any(fork):
            return _ENVS[h]
        with _LOCK:
            vec = _FORKS.get((h, fork))
        if vec is None:
            vec, _ = self._new_vec(_ENVS[h].lfjax_seeds)
            with _LOCK:
                _FORKS[(h, fork)] = vec
        return vec

    def _host_step(self, handle, action):
        """``handle [*B]`` (size-1 dims where not batched), ``action [*B, E]``: one step of each vector env."""
        handle, action = np.asarray(handle), np.asarray(action, np.int64)
        batch, e = action.shape[:-1], action.shape[-1]
        handle = handle.reshape(handle.shape + (1,) * (len(batch) - handle.ndim))
        broadcast = tuple(d for d in range(len(batch)) if handle.shape[d] == 1 and batch[d] > 1)
        obs = np.zeros(batch + (e, self.obs_dim), np.float32)
        final = np.zeros_like(obs)
        reward = np.zeros(batch + (e,), np.float32)
        terminated = np.zeros(batch + (e,), bool)
        truncated = np.zeros(batch + (e,), bool)
        for idx in np.ndindex(*batch):
            vec = self._env_at(handle, idx, broadcast)
            o, r, term, trunc, info = vec.step(action[idx] + self.action_start)
            obs[idx] = final[idx] = _flat(o, e)
            if "_final_obs" in info:
                for i in np.nonzero(info["_final_obs"])[0]:
                    final[idx][i] = np.asarray(info["final_obs"][i], np.float32).reshape(-1)
            reward[idx], terminated[idx], truncated[idx] = r, term, trunc
        return obs, reward, terminated, truncated, final

    # -- what lfjax.envs.reset/step call (traced) -----------------------------
    # pure_callback, not io_callback: evaluation's while_loop runs under vmap with a
    # batched predicate, where JAX refuses effects. The step's outputs always feed
    # the next step, so it is neither dropped nor repeated; under vmap
    # (expand_dims) one host call serves every seed (and head).
    def reset_batch(self, key: jax.Array, num_envs: int):
        out = (jax.ShapeDtypeStruct((num_envs, self.obs_dim), jnp.float32), jax.ShapeDtypeStruct((), jnp.int32))
        return jax.pure_callback(
            partial(self._host_reset, num_envs=num_envs), out, jax.random.key_data(key), vmap_method="expand_dims"
        )

    def step_batch(self, handle, action: jax.Array):
        e = action.shape[0]
        out = (
            jax.ShapeDtypeStruct((e, self.obs_dim), jnp.float32),
            jax.ShapeDtypeStruct((e,), jnp.float32),
            jax.ShapeDtypeStruct((e,), jnp.bool_),
            jax.ShapeDtypeStruct((e,), jnp.bool_),
            jax.ShapeDtypeStruct((e, self.obs_dim), jnp.float32),
        )
        obs, reward, terminated, truncated, final = jax.pure_callback(
            self._host_step, out, handle, action, vmap_method="expand_dims"
        )
        return obs, handle, reward, terminated, truncated, final


def describe(name: str, sticky_prob: float, max_episode_steps: int) -> dict:
    """The fields of ``gymnasium:<id>``'s :class:`lfjax.envs.EnvSpec` (which
    :func:`lfjax.envs.make_env` builds); one-line errors for spaces lfjax cannot learn on."""
    gid = gym_id(name)
    probe = make_single(gid, sticky_prob, max_episode_steps)
    gymnasium = _gymnasium(gid)
    obs_space, act_space = probe.observation_space, probe.action_space
    probe.close()
    if not isinstance(act_space, gymnasium.spaces.Discrete):
        raise ConfigError(f"env={name!r}: the action space is {act_space}; lfjax needs a Discrete action space")
    if not isinstance(obs_space, gymnasium.spaces.Box):
        raise ConfigError(f"env={name!r}: the observation space is {obs_space}; lfjax needs a Box (flattened)")
    shape = tuple(int(d) for d in obs_space.shape)
    obs_dim = int(np.prod(shape)) if shape else 1
    small_ints = np.dtype(obs_space.dtype) in (np.dtype(bool), np.dtype(np.uint8))
    env = GymnasiumEnv(
        gid=gid,
        sticky_prob=float(sticky_prob),
        max_episode_steps=int(max_episode_steps),
        obs_dim=obs_dim,
        action_start=int(act_space.start),
    )
    return dict(
        name=name,
        env=env,
        params=None,
        obs_shape=shape or (1,),
        obs_dim=obs_dim,
        num_actions=int(act_space.n),
        minatar=is_minatar_id(gid),
        obs_dtype=jnp.uint8 if small_ints else jnp.float32,
    )


# ---------------------------------------------------------------------------
# Checkpoints: the host envs beside state.msgpack
# ---------------------------------------------------------------------------


def host_file(ck_dir: Path, chunk: int) -> Path:
    """The host envs after ``chunk`` chunks. Written before ``state.msgpack`` and the
    older ones removed after it, so a crash anywhere leaves the state's own."""
    return Path(ck_dir) / f"host_envs-{chunk}.pkl"


def _restores(blob: bytes) -> str | None:
    """None if two unpickled copies of the envs step alike; else why not."""
    try:
        a, b = pickle.loads(blob), pickle.loads(blob)
        for h in a:
            act = np.zeros(a[h].num_envs, np.int64) + int(a[h].single_action_space.start)
            ra, rb = a[h].step(act), b[h].step(act)
            if not (np.array_equal(ra[0], rb[0]) and np.array_equal(ra[1], rb[1])):
                return "its restored copies step differently"
    except Exception as e:  # Box2D's LunarLander: AssertionError in step
        return f"a restored copy fails to step ({type(e).__name__})"
    return None


def save_host_envs(ck_dir: Path, chunk: int, handles) -> None:
    """The host envs of ``handles`` (a state's ``env_state``) into ``ck_dir/host_envs-<chunk>.pkl``
    (atomic), or why they cannot be."""
    with _LOCK:
        envs = {int(h): _ENVS[int(h)] for h in np.asarray(handles).ravel()}
    try:
        blob = pickle.dumps(envs)
        why = _restores(blob)
    except Exception as e:
        why = f"they cannot be pickled ({type(e).__name__})"
    payload = {"chunk": chunk, "envs": None if why else blob, "next": _NEXT[0], "why_not": why}
    Path(ck_dir).mkdir(exist_ok=True)
    path = host_file(ck_dir, chunk)
    tmp = path.with_name(path.name + ".tmp")  # as lfjax.io.store writes: aside, then renamed
    with open(tmp, "wb") as f:
        pickle.dump(payload, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def load_host_envs(ck_dir: Path, env_name: str, chunk: int) -> None:
    """Replace this process's host envs with those saved after ``chunk`` chunks (the
    state's); :class:`ConfigError` if the checkpoint has none, or others."""
    path = host_file(ck_dir, chunk)
    if not path.is_file():
        raise ConfigError(f"resume: {path} is missing; an env={env_name} run resumes only with its host envs")
    payload = pickle.loads(path.read_bytes())
    if payload["envs"] is None:
        raise ConfigError(f"resume: env={env_name} cannot resume exactly: its host envs {payload['why_not']}")
    if payload["chunk"] != chunk:
        raise ConfigError(
            f"resume: {path} is of chunk {payload['chunk']}, state.msgpack of chunk {chunk} (a crash between the two)"
        )
    envs = pickle.loads(payload["envs"])
    with _LOCK:
        _ENVS.update(envs)
        _NEXT[0] = max(_NEXT[0], payload["next"])


def why_not_resumable(ck_dir: Path) -> str | None:
    """Why the host envs saved in ``ck_dir`` cannot resume (Box2D's), or None (they can, or none were saved)."""
    for p in sorted(Path(ck_dir).glob("host_envs-*.pkl")):
        why = pickle.loads(p.read_bytes())["why_not"]
        if why:
            return why
    return None


def prune_host_envs(ck_dir: Path, chunk: int) -> None:
    """Remove the host envs of other chunks (once ``state.msgpack`` is of ``chunk``)."""
    for p in Path(ck_dir).glob("host_envs-*.pkl"):
        if p != host_file(ck_dir, chunk):
            p.unlink(missing_ok=True)
