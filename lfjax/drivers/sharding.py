"""The run axis (grid points x seeds) sharded over devices and hosts.

Runs are independent, so the program is ``shard_map(vmap(fn))`` over a 1-D
mesh ``("runs",)``: every device runs its block of runs, no collectives.
With ``data_shards=N`` the mesh is ``("runs", "data")``, N devices per block of
runs: each holds 1/N of every run's envs and replay (the leaves
:func:`state_specs` names) and a copy of its parameters, and the only
collectives are the data axis's (gradients, episode counts). The
mesh spans ``jax.devices()``, i.e. every host's devices once
``jax.distributed.initialize`` has run (:func:`initialize_from_env`); each
process then reads and writes only the rows its own devices hold
(:func:`local`, :func:`from_local`). A run count that does not divide the
device count is padded with copies of the last run, whose outputs are dropped.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from lfjax.config import AUTO, DATA_AXIS, make_config, parse_overrides, split_time_limit
from lfjax.errors import ConfigError
from lfjax.hyper import num_runs

RUNS = P("runs")  # the run axis: every state leaf's, unless state_specs splits it further

ENV_VARS = ("LFJAX_COORDINATOR", "LFJAX_NUM_PROCESSES", "LFJAX_PROCESS_ID")


def initialize_from_env() -> bool:
    """``jax.distributed.initialize`` from ``LFJAX_COORDINATOR`` (host:port),
    ``LFJAX_NUM_PROCESSES`` and ``LFJAX_PROCESS_ID``; False if none is set."""
    given = {k: os.environ.get(k) for k in ENV_VARS}
    if not any(given.values()):
        return False
    missing = [k for k, v in given.items() if not v]
    if missing:
        raise ConfigError(f"multi-process launch needs all of {', '.join(ENV_VARS)}; missing {', '.join(missing)}")
    if not _initialized():
        jax.distributed.initialize(
            coordinator_address=given["LFJAX_COORDINATOR"],
            num_processes=int(given["LFJAX_NUM_PROCESSES"]),
            process_id=int(given["LFJAX_PROCESS_ID"]),
        )
    return True


# XLA CPU ends the process when a collective's participants have not all arrived
# within 40 s. CI aborted a 2-shard test script so twice (2026-12-17, 2026-12-19),
# each time beside the suite's other worker, read then as a shard fallen behind; a
# device split waits this long instead, for a shard that is only late. The next abort
# waited all 300 s: a deadlock, from XLA CPU's queue of programs, which driver.step
# now keeps to one chunk (the earlier two were likely the same).
COLLECTIVE_TIMEOUT_S = 300
_TIMEOUT_FLAG = "xla_cpu_collective_call_terminate_timeout_seconds"


def with_collective_timeout(flags: str) -> str:
    """``XLA_FLAGS`` text with XLA CPU's collective timeout at :data:`COLLECTIVE_TIMEOUT_S`
    (one already given stands)."""
    if _TIMEOUT_FLAG in flags:
        return flags
    return f"{flags} --{_TIMEOUT_FLAG}={COLLECTIVE_TIMEOUT_S}".strip()


def raise_collective_timeout() -> None:
    """This process's ``XLA_FLAGS`` through :func:`with_collective_timeout`: XLA reads
    them when the backend starts, so only a call before that takes effect."""
    os.environ["XLA_FLAGS"] = with_collective_timeout(os.environ.get("XLA_FLAGS", ""))


def split_cpu(n: int, strict: bool = True) -> int:
    """Make this process's CPU ``n`` XLA devices; returns the devices now visible.

    One XLA CPU device runs its program as one stream of ops, and a cpu preset's
    ops are mostly too small for XLA's intra-op threads, so several runs vmapped
    on one device leave cores idle; sharded over ``n`` devices (``devices=n``)
    their blocks run side by side (``python -m benchmarks.seed_devices``). Only
    before anything starts the backend (importing gymnax does). A device count
    already forced by ``XLA_FLAGS`` stands. No effect on an accelerator's devices.
    ``strict=False``: a backend already started keeps its devices (no error).
    """
    if n < 1:
        raise ConfigError(f"cpu_devices={n}: expected a positive count")
    if n > 1:
        raise_collective_timeout()
    if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
        try:
            jax.config.update("jax_num_cpu_devices", n)
        except RuntimeError:
            have = len(jax.devices("cpu"))
            if have != n and strict:
                raise ConfigError(
                    f"cpu_devices={n}: the XLA backend already started with {have} CPU device(s); "
                    "split the CPU before anything runs on it"
                ) from None
    return len(jax.devices())


def split_cpu_for_data_shards(argv: list[str]) -> None:
    """The CLI's split of the CPU for ``data_shards`` (given, ``auto``, or a resumed run's
    from its config.json): ``N x devices`` XLA devices, before the backend starts.
    Anything it cannot read is left to the CLI's own parsing, which names what is wrong."""
    try:
        over = parse_overrides(split_time_limit(argv)[0])  # the sitting's bound is not the run's
        if over.get("resume"):
            over = json.loads((Path(over["resume"]) / "config.json").read_text())
        else:
            over = resolve_data_shards(over, len(os.sched_getaffinity(0)))
        n, runs = int(over.get("data_shards", 1)), int(over.get("devices", 0))
    except (ConfigError, OSError, ValueError, TypeError):
        return
    if n > 1 and not _initialized():
        split_cpu(n * max(runs, 1), strict=False)


# At 2 on 2 cores one seed trains 1.2-1.5x faster (benchmarks.data_shards: lf and dqn,
# both learners; pqn's CartPole 1.85x); more shards are untimed, and each adds a
# participant to every update's all-reduce.
AUTO_SHARDS = 2
# Agents whose one seed trains slower on 2 shards than on one device, so auto keeps 1:
# AD's attention matmuls already keep XLA's intra-op threads busy, and halving them
# only adds the rendezvous (Breakout, 2026-12-18: 0.87x replay, 0.83x pqn).
AUTO_UNSHARDED_AGENTS = ("ad",)


def resolve_data_shards(overrides: dict, cpu_devices: int) -> dict:
    """``overrides`` with ``data_shards=auto`` (the CLI's default: also when not given)
    made a count: 2 where the run is one run (one seed, no grid) on a CPU of
    ``cpu_devices >= 2`` devices (0: not a CPU backend), in one process, of an agent not
    in :data:`AUTO_UNSHARDED_AGENTS`, where ``data_shards=2`` is a valid config (a jax
    env; 2 dividing its envs, and the replay's batch and buffer or pqn's per-shard
    minibatches); else 1. Its seeds would otherwise leave a core idle; several runs
    fill the cores themselves. A resumed run keeps its config.json's count."""
    if overrides.get("resume") or overrides.get("data_shards", AUTO) != AUTO:
        return overrides
    rest = {k: v for k, v in overrides.items() if k != "data_shards"}
    n = 1
    if cpu_devices >= AUTO_SHARDS and not _initialized():
        cfg = make_config(rest)  # a bad key is reported here, as the CLI would
        if num_runs(cfg) == 1 and cfg.devices in (0, 1) and cfg.agent not in AUTO_UNSHARDED_AGENTS:
            try:
                make_config(dict(rest, data_shards=AUTO_SHARDS))  # every other condition
                n = AUTO_SHARDS
            except ConfigError:
                pass
    return dict(rest, data_shards=n)


def devices_for(num_runs: int, visible: int) -> int:
    """The most devices (at most ``visible``) that ``num_runs`` runs fill without padding."""
    return max(d for d in range(1, min(num_runs, visible) + 1) if num_runs % d == 0)


def _initialized() -> bool:
    from jax._src import distributed

    return distributed.global_state.client is not None


class Layout(NamedTuple):
    """Where each run lives: ``padded`` rows, this process holding ``[lo, hi)``."""

    mesh: Mesh
    num_runs: int  # real runs
    padded: int  # a multiple of the device count
    lo: int
    hi: int

    @property
    def data_shards(self) -> int:
        return self.mesh.shape.get(DATA_AXIS, 1)

    @property
    def sharding(self) -> NamedSharding:
        return NamedSharding(self.mesh, RUNS)

    @property
    def local_runs(self) -> range:
        """Global indices of this process's real (unpadded) runs."""
        return range(self.lo, min(self.hi, self.num_runs))


def make_layout(num_runs: int, devices: int = 0, data_shards: int = 1) -> Layout:
    """``devices``: the devices the runs are sharded over, 0 = every visible device (all
    hosts'), N = the first N (one process only); each of them takes ``data_shards``
    devices (one process only), so ``devices x data_shards`` in all."""
    devs = jax.devices()
    if data_shards > 1:
        if jax.process_count() > 1:
            raise ConfigError(f"data_shards={data_shards}: one process only ({jax.process_count()} running)")
        have = len(devs)
        if have < data_shards or devices * data_shards > have:
            need = max(devices, 1) * data_shards
            raise ConfigError(
                f"data_shards={data_shards}: needs {need} devices, {have} visible ({devs[0].platform}); on a CPU "
                "split it first (python -m lfjax.train does; in Python: lfjax.drivers.sharding.split_cpu)"
            )
        groups = devices or have // data_shards
        devs = devs[: groups * data_shards]
        mesh = Mesh(np.asarray(devs).reshape(groups, data_shards), ("runs", DATA_AXIS))
        padded = -(-num_runs // groups) * groups
        return Layout(mesh, num_runs, padded, 0, padded)
    if devices:
        if devices > len(devs):
            raise ConfigError(f"devices={devices}: only {len(devs)} visible ({devs[0].platform})")
        if jax.process_count() > 1 and devices != len(devs):
            raise ConfigError(f"devices={devices}: with {jax.process_count()} processes use devices=0 (all)")
        devs = devs[:devices]
    d = len(devs)
    padded = -(-num_runs // d) * d
    mesh = Mesh(np.asarray(devs), ("runs",))
    per = padded // d
    mine = [i for i, dev in enumerate(devs) if dev.process_index == jax.process_index()]
    return Layout(mesh, num_runs, padded, mine[0] * per, (mine[-1] + 1) * per)


def state_specs(layout: Layout, state_type):
    """The partition of a run's state (a ``TrainState`` of ``[R, ...]`` leaves), as a
    pytree prefix of it: the run axis over ``"runs"``; with data shards, also every
    env's leaves (axis 1, after the run axis) and the replay's (``[R, T, E, ...]``:
    axis 2) over ``"data"``. Everything else (parameters, optimiser, counters, key)
    is the same on every shard."""
    runs = P("runs")
    if layout.data_shards == 1:
        return runs
    env = P("runs", DATA_AXIS)
    per_env = dict(env_state=env, obs=env, context=env, is_first=env, ep_return=env, ep_length=env)
    return state_type(
        **{f: per_env.get(f, runs) for f in state_type._fields if f != "buffer_state"},
        buffer_state=P("runs", None, DATA_AXIS),
    )


def pad_rows(layout: Layout, x: np.ndarray) -> np.ndarray:
    """``[num_runs, ...]`` -> ``[padded, ...]``, repeating the last run."""
    extra = layout.padded - x.shape[0]
    return np.concatenate([x, np.repeat(x[-1:], extra, axis=0)]) if extra else x


def from_global(layout: Layout, tree):
    """Host arrays of all ``padded`` rows (every process has them) -> sharded arrays."""

    def put(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, layout.sharding, lambda idx: x[idx])

    return jax.tree.map(put, tree)


def from_local(layout: Layout, tree, specs=RUNS):
    """This process's rows ``[hi - lo, ...]`` -> sharded arrays of ``padded`` rows.

    ``specs``: a pytree prefix of ``tree``'s PartitionSpecs (:func:`state_specs`; the
    default, the run axis only, is ``layout.sharding``'s). Given the state's, the arrays
    are placed as the chunk programs take them, where the run axis alone would hold a
    data-sharded leaf whole on each device, and the next call would compile the program
    again for that placement."""

    def put(spec, x):
        x = np.asarray(x)
        sharding = NamedSharding(layout.mesh, spec)
        return jax.make_array_from_process_local_data(sharding, x, (layout.padded, *x.shape[1:]))

    return jax.tree.map(lambda spec, sub: jax.tree.map(lambda x: put(spec, x), sub), specs, tree, is_leaf=_is_spec)


def _is_spec(x) -> bool:
    return isinstance(x, P)


def local(layout: Layout, tree):
    """Sharded arrays -> numpy of this process's rows ``[hi - lo, ...]``, in order."""

    def get(x):
        if jax.process_count() == 1:  # every row is here (data shards: across devices)
            return np.asarray(x)
        shards = sorted(x.addressable_shards, key=lambda s: s.index[0].start or 0)
        seen, parts = set(), []
        for s in shards:  # a replicated axis would repeat rows: keep each block once
            start = s.index[0].start or 0
            if start not in seen:
                seen.add(start)
                parts.append(np.asarray(s.data))
        return np.concatenate(parts)

    return jax.tree.map(get, tree)


def shard_runs(layout: Layout, fn, batched_args: tuple, donate: tuple[int, ...] = (), out_specs=None):
    """``jit(shard_map(vmap(fn)))``: arguments flagged True carry the run axis, the
    others (e.g. a chunk index) are the same for every run; an argument given a
    PartitionSpec (or a pytree prefix of them, :func:`state_specs`) carries the run
    axis sharded so. ``out_specs``: the outputs' (default: the run axis). Arguments
    in ``donate`` are consumed by the call (their buffers become the outputs')."""
    in_axes = tuple(None if b is False else 0 for b in batched_args)
    specs = tuple(P("runs") if b is True else P() if b is False else b for b in batched_args)
    # runs never talk and data shards hold one set of parameters (pmean'd gradients),
    # so the replication checks have nothing to check
    return jax.jit(
        jax.shard_map(
            jax.vmap(fn, in_axes=in_axes),
            mesh=layout.mesh,
            in_specs=specs,
            out_specs=P("runs") if out_specs is None else out_specs,
            check_vma=False,
        ),
        donate_argnums=donate,
    )
