"""Saved policies: ``load(out_dir)`` gives an object that acts on raw observations.

from lfjax.io import policy
pi = policy.load("runs/breakout-lf-...")      # seed 0, the acting head
pi.reset()
a = pi.act(obs)                               # greedy; pi.act(obs, epsilon=0.05, key=k)
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from lfjax.config import ConfigError, make_config
from lfjax.hyper import run_grid, sweep_points
from lfjax.io.store import FORMAT_VERSION, CheckpointError, restore_msgpack
from lfjax.learners.trainer import make_trainer


def _read_run(out_dir: str | Path):
    out = Path(out_dir)
    cfg_path, ck = out / "config.json", out / "checkpoint"
    if not cfg_path.is_file():
        raise CheckpointError(f"out={str(out)!r} holds no config.json: not an lfjax run directory")
    if not (ck / "params.msgpack").is_file() or not (ck / "meta.json").is_file():
        raise CheckpointError(f"out={str(out)!r} holds no checkpoint/params.msgpack + meta.json")
    cfg = make_config(json.loads(cfg_path.read_text()))
    meta = json.loads((ck / "meta.json").read_text())
    if meta.get("agent") != cfg.agent or meta.get("env") != cfg.env:
        raise CheckpointError(
            f"checkpoint is for agent={meta.get('agent')} env={meta.get('env')}, "
            f"config says agent={cfg.agent} env={cfg.env}"
        )
    return out, cfg, meta


def params_template(trainer, num_runs: int):
    """Zeros shaped as ``num_runs`` runs' parameters (leading axis), to restore a checkpoint into."""
    shapes = jax.eval_shape(jax.vmap(trainer.agent.init), jax.random.split(jax.random.key(0), num_runs))
    return jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes)


def load_params(out_dir: str | Path):
    """(config, trainer, params with runs on the leading axis) of a finished run.

    A run is a seed; with a sweep, run ``point * num_seeds + seed``."""
    out, cfg, meta = _read_run(out_dir)
    if meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint format_version={meta.get('format_version')}; this lfjax reads {FORMAT_VERSION}"
        )
    trainer = make_trainer(cfg)
    params = restore_msgpack(out / "checkpoint" / "params.msgpack", params_template(trainer, run_grid(cfg).num_runs))
    return cfg, trainer, jax.tree.map(jnp.asarray, params)


class Policy:
    """Acts on raw observations, carrying its own recurrent context."""

    def __init__(self, trainer, params, head: str = "act"):
        if head not in trainer.head_names:
            raise ConfigError(f"head={head!r} is not accepted; choose one of: {', '.join(trainer.head_names)}")
        self.trainer = trainer
        self.params = params
        self.weights = jnp.asarray(trainer.heads[trainer.head_names.index(head)])
        agent = trainer.agent
        self._act = jax.jit(agent.act)
        self.reset()

    def reset(self) -> None:
        """Call at an episode start: the context goes back to zeros."""
        self.context = self.trainer.agent.init_context()

    def q_values(self, obs) -> np.ndarray:
        """``[C, A]`` every cell's Q-values; advances the context."""
        obs = jnp.asarray(obs, jnp.float32).reshape(-1)
        q, self.context = self._act(self.params, self.context, obs)
        return np.asarray(q)

    def act(self, obs, epsilon: float = 0.0, key: jax.Array | None = None) -> int:
        q = self.q_values(obs)
        if epsilon > 0:
            if key is None:
                raise ValueError("act(epsilon > 0) needs a key")
            k1, k2 = jax.random.split(key)
            if float(jax.random.uniform(k1)) < epsilon:
                return int(jax.random.randint(k2, (), 0, q.shape[-1]))
        return int(np.argmax(np.asarray(self.weights) @ q))


def load(out_dir: str | Path, seed: int = 0, head: str = "act", point: int = 0) -> Policy:
    """The policy of ``seed`` (and, for a sweep, grid ``point``) of a finished run."""
    cfg, trainer, params = load_params(out_dir)
    if not 0 <= seed < cfg.num_seeds:
        raise ConfigError(f"seed={seed}: the run has seeds 0..{cfg.num_seeds - 1}")
    num_points = len(sweep_points(cfg))
    if not 0 <= point < num_points:
        raise ConfigError(f"point={point}: the run has grid points 0..{num_points - 1}")
    run = point * cfg.num_seeds + seed
    return Policy(trainer, jax.tree.map(lambda x: x[run], params), head)
