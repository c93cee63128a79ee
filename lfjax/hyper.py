"""Hyperparameters that are traced, not static: one compilation serves a grid.

``sweep.lr=[1e-4,3e-4] sweep.gamma=[0.99,0.995]`` (or ``Config.sweep``) names
a grid; every point x ``num_seeds`` is one run of a single ``jit(vmap(...))``
call. The swept values ride in the training state as a :class:`Hyper`
(float32 scalars per run), so they are ordinary traced inputs: shape and
structure of the program do not depend on them.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class Hyper(NamedTuple):
    """Per-run traced settings (``[]`` each; ``[R]`` batched over runs)."""

    lr: jax.Array
    gamma: jax.Array
    eps_start: jax.Array
    eps_end: jax.Array
    eps_fraction: jax.Array


def from_config(cfg, **values) -> Hyper:
    """The config's own values, or ``values`` where given (one grid point)."""
    return Hyper(**{k: jnp.float32(values.get(k, getattr(cfg, k))) for k in Hyper._fields})


class RunGrid(NamedTuple):
    """Every run of a config: the grid points x seeds, point-major."""

    labels: list[dict]  # per run: {"point": p, <swept name>: value, ..., "seed": i}; {"seed": i} without a sweep
    point: np.ndarray  # [R] grid point of each run
    seed: np.ndarray  # [R] seed index (within the point) of each run
    hyper: Hyper  # leaves float32 [R]
    points: list[dict]  # the grid: one {name: value} per point ([{}] without a sweep)

    @property
    def num_runs(self) -> int:
        return len(self.labels)


def seed_keys(seed: int, num_seeds: int) -> jax.Array:
    """Seed i of a run gets the same key whatever ``num_seeds`` is (``[num_seeds]`` keys)."""
    base = jax.random.key(seed)
    return jnp.stack([jax.random.fold_in(base, i) for i in range(num_seeds)])


def sweep_points(cfg) -> list[dict]:
    names = [n for n, _ in cfg.sweep]
    return [dict(zip(names, vals, strict=True)) for vals in itertools.product(*(v for _, v in cfg.sweep))]


def num_runs(cfg) -> int:
    """Grid points x seeds, without touching the XLA backend (:func:`run_grid` does)."""
    return len(sweep_points(cfg)) * cfg.num_seeds


def run_grid(cfg) -> RunGrid:
    points = sweep_points(cfg)
    labels, point, seed, rows = [], [], [], []
    for p, values in enumerate(points):
        for i in range(cfg.num_seeds):
            labels.append(dict(point=p, **values, seed=i) if cfg.sweep else dict(seed=i))
            point.append(p)
            seed.append(i)
            rows.append(from_config(cfg, **values))
    hyper = Hyper(*(np.asarray([getattr(r, k) for r in rows], np.float32) for k in Hyper._fields))
    return RunGrid(labels, np.asarray(point), np.asarray(seed), hyper, points)
