"""The chunk driver: a run's chunks, one jitted call each, and what happens between them.

Every run that goes chunk by chunk goes through here: the CLI (:func:`lfjax.run.run`,
and through it the experiments and sweeps) and the benchmarks, which step the
same calls one at a time to time them. The numbers are those of the pure
``make_train(cfg)(key)``; chunking only adds the places where Python looks at them.

    s = setup(cfg)                       # trainer, run grid, device layout, sharded fns
    carry = initial(s)                   # or resumed(s, pdir)
    carry = drive(s, carry, Hooks(...))  # every chunk left, with the hooks between them
    carry, m = step(s, carry)            # or one chunk (the benchmarks)

Between two chunks :func:`drive` runs the optional :class:`Hooks`, in this
order: the divergence guard, the metrics rows, the periodic checkpoint, the
evaluation along the run (``eval_every``), the progress bar. A Ctrl-C (or
SIGTERM) is held while a chunk's call runs, lands after it, and leaves a
checkpoint of the newest state.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np
from jax import lax
from jax.sharding import PartitionSpec as P
from tqdm import tqdm

from lfjax.config import Config
from lfjax.drivers import sharding
from lfjax.env_names import is_gymnasium
from lfjax.errors import Diverged
from lfjax.host_env import load_host_envs, prune_host_envs, save_host_envs
from lfjax.hyper import Hyper, RunGrid, run_grid
from lfjax.io.store import load_state, save_params, save_state
from lfjax.learners.trainer import ChunkMetrics, EvalResult, Trainer, TrainState, make_trainer, seed_keys, split_run_key

# ---------------------------------------------------------------------------
# A run's pieces: the sharded functions and their inputs
# ---------------------------------------------------------------------------


class RunFns(NamedTuple):
    """The trainer's functions over the sharded run axis (see lfjax.drivers.sharding)."""

    init: Any  # (key data [R, 2], Hyper [R]) -> TrainState [R]
    warmup_chunk: Any  # (TrainState [R], chunk index) -> (TrainState, ChunkMetrics [R])
    train_chunk: Any
    evaluate: Any  # (params [R], key data [R, 2]) -> EvalResult [R]


def strongly_typed(tree):
    """``tree`` with no weakly typed leaf (a Python scalar's type, e.g. gymnax's ``time=0``).

    A state that goes to the host and back (a checkpoint, a resume) comes back
    strongly typed; a chunk program traced on the weak types is then not the one
    it is called with, and every resume compiled each chunk program again (the
    persistent cache missed it too). Typed so from the start, there is one program.
    """
    return jax.tree.map(lambda x: lax.convert_element_type(x, x.dtype) if jax.typeof(x).weak_type else x, tree)


def sharded_fns(trainer: Trainer, layout: sharding.Layout, donate: bool = True) -> RunFns:
    """``jit(shard_map(vmap(...)))`` of the trainer's pieces; keys enter as key data.

    ``donate=False`` keeps each chunk's input state alive (a second replay per
    call): only the benchmarks' side-by-side row wants that.
    """

    def init(key_data, hyper):
        k_init, _ = split_run_key(jax.random.wrap_key_data(key_data))
        return strongly_typed(trainer.init(k_init, hyper))

    def evaluate(params, key_data):
        _, k_eval = split_run_key(jax.random.wrap_key_data(key_data))
        return trainer.evaluate(params, k_eval)

    # A chunk consumes the state it is given: without donation every call
    # allocates (and the OS zero-fills) a second copy of the replay, which for
    # the cpu preset is ~0.2 GB per seed; on 2 cores that was most of a short
    # chunk's time (benchmarks.throughput, seed scaling).
    consumed = (0,) if donate else ()
    st = sharding.state_specs(layout, TrainState)  # data shards: each holds its envs' part

    def chunk_fn(fn):
        return sharding.shard_runs(layout, fn, (st, False), donate=consumed, out_specs=(st, P("runs")))

    return RunFns(
        init=sharding.shard_runs(layout, init, (True, True), out_specs=st),
        warmup_chunk=chunk_fn(trainer.warmup_chunk),
        train_chunk=chunk_fn(trainer.train_chunk),
        evaluate=sharding.shard_runs(layout, evaluate, (True, True)),
    )


def run_key_data(cfg: Config, grid: RunGrid, layout: sharding.Layout) -> np.ndarray:
    """Every run's key data, padded rows included (numpy ``[padded, 2]``): run r is
    seed ``grid.seed[r]`` of its point, so every grid point sees the same seeds
    (common random numbers across the grid)."""
    kd = np.asarray(jax.random.key_data(seed_keys(cfg.seed, cfg.num_seeds)))[grid.seed]
    return sharding.pad_rows(layout, kd)


def run_inputs(cfg: Config, grid: RunGrid, layout: sharding.Layout):
    """Sharded (key data, hyper) of every run (:func:`run_key_data`)."""
    hyper = Hyper(*(sharding.pad_rows(layout, np.asarray(h)) for h in grid.hyper))
    return sharding.from_global(layout, run_key_data(cfg, grid, layout)), sharding.from_global(layout, hyper)


def eval_key_data(s: Setup, chunk: int):
    """Sharded key data for the evaluation after ``chunk`` chunks (``eval_every``): each
    run's key folded with the chunk index, so no two points share episodes' dice and
    the final evaluation keeps the run's own key (its numbers do not depend on
    ``eval_every``)."""
    keys = jax.random.wrap_key_data(run_key_data(s.cfg, s.grid, s.layout))
    folded = jax.vmap(jax.random.fold_in, in_axes=(0, None))(keys, chunk)
    return sharding.from_global(s.layout, np.asarray(jax.random.key_data(folded)))


class Setup(NamedTuple):
    """What stays fixed for a driven run's life: the runs of one config (grid points x seeds)."""

    cfg: Config
    trainer: Trainer
    grid: RunGrid
    layout: sharding.Layout
    fns: RunFns
    key_data: Any  # sharded [padded, 2]: each run's key, split into init and eval keys
    hyper: Hyper  # sharded [padded]

    @property
    def labels(self) -> list[dict]:
        """One per run of this process, in row order: ``{"seed": s}`` or point, swept values, seed."""
        return [self.grid.labels[r] for r in self.layout.local_runs]


def setup(cfg: Config, donate: bool = True) -> Setup:
    """Everything a run needs before its first chunk; nothing is compiled yet."""
    trainer = make_trainer(cfg)
    grid = run_grid(cfg)
    layout = sharding.make_layout(grid.num_runs, cfg.devices, cfg.data_shards)
    key_data, hyper = run_inputs(cfg, grid, layout)
    return Setup(cfg, trainer, grid, layout, sharded_fns(trainer, layout, donate), key_data, hyper)


class Carry(NamedTuple):
    """What one chunk hands the next: the state, and how many chunks made it."""

    state: TrainState  # sharded; consumed by the next chunk's call
    chunk: int  # chunks done, i.e. the index of the next one


def to_host(layout: sharding.Layout, state: TrainState) -> TrainState:
    """This process's rows of a sharded TrainState as numpy (key as key data)."""
    return sharding.local(layout, state._replace(key=jax.random.key_data(state.key)))


def from_host(layout: sharding.Layout, host: TrainState) -> TrainState:
    state = sharding.from_local(layout, host, sharding.state_specs(layout, TrainState))
    return state._replace(key=jax.random.wrap_key_data(state.key))


def initial(s: Setup) -> Carry:
    return Carry(s.fns.init(s.key_data, s.hyper), 0)


def resumed(s: Setup, pdir: Path) -> Carry:
    """The state of ``pdir/checkpoint`` (shaped by a fresh initial state); for
    ``gymnasium:<id>`` also the host envs, as they were at that checkpoint."""
    host, start = load_state(pdir, to_host(s.layout, initial(s).state))
    if is_gymnasium(s.cfg.env):
        load_host_envs(pdir / "checkpoint", s.cfg.env, start)
    return Carry(from_host(s.layout, host), start)


# ---------------------------------------------------------------------------
# Chunks
# ---------------------------------------------------------------------------


def step(s: Setup, carry: Carry) -> tuple[Carry, ChunkMetrics]:
    """The next chunk: a warm-up chunk while the replay fills, a train chunk after.

    ``carry.state`` is consumed (donated): use the returned one. The metrics
    are sharded like the state (:func:`lfjax.drivers.sharding.local` for this process's rows).
    It dispatches the chunk once the one before has finished, and returns without waiting.
    """
    c = carry.chunk
    chunk_fn = s.fns.warmup_chunk if c < s.trainer.shape.warmup_chunks else s.fns.train_chunk
    # One chunk in flight. XLA CPU lets 32 programs per device wait to run; the 33rd's
    # launch then holds one of its client's threads (as many as the cores, at least the
    # devices) until a slot frees, and on data shards the thread one device's part of an
    # earlier program needs to reach that program's all-reduce can be the one left: the
    # other part waits at the rendezvous for ever (CI's aborts, 2026-12-17 and -19; the
    # test scripts stepped without looking at a chunk's result). :func:`drive` waits on
    # each chunk's metrics anyway, so this costs it nothing.
    jax.block_until_ready(carry.state)
    state, m = chunk_fn(carry.state, c)
    return Carry(state, c + 1), m


def warm_up(s: Setup, carry: Carry) -> Carry:
    """Every warm-up chunk not yet run (the benchmarks time train chunks after it)."""
    while carry.chunk < s.trainer.shape.warmup_chunks:
        carry, _ = step(s, carry)
    return carry


def evaluate(s: Setup, carry: Carry, key_data=None) -> EvalResult:
    """The policies' evaluation, as numpy rows of this process's runs (padding included);
    ``key_data``: another evaluation's keys (:func:`eval_key_data`), else the final one's."""
    return sharding.local(s.layout, s.fns.evaluate(carry.state.params, s.key_data if key_data is None else key_data))


# ---------------------------------------------------------------------------
# Between chunks: the hooks
# ---------------------------------------------------------------------------


def check_finite(m: ChunkMetrics, params, step: int, labels: list[dict]) -> None:
    """Raise :class:`Diverged` if a loss or parameter of any run is NaN or inf.

    ``m`` and ``params``: numpy rows of this process's runs, one per label.
    """
    n = len(labels)
    loss = np.asarray(m.loss)[:n]  # [R, C]
    bad_loss = ~np.isfinite(loss)
    bad_params = np.zeros(n, bool)
    for leaf in jax.tree.leaves(params):
        a = np.asarray(leaf)[:n].reshape(n, -1)
        bad_params |= ~np.isfinite(a).all(axis=1)
    if bad_loss.any() or bad_params.any():
        bad = np.nonzero(bad_loss.any(1) | bad_params)[0].tolist()
        if all(list(labels[i]) == ["seed"] for i in bad):
            which = f"seed(s) {[labels[i]['seed'] for i in bad]}"
        else:
            which = "run(s) " + "; ".join(" ".join(f"{k}={v}" for k, v in labels[i].items()) for i in bad)
        cells = sorted(set(np.nonzero(bad_loss.any(0))[0].tolist()))
        raise Diverged(
            f"diverged at env step {step}: non-finite loss or parameters in {which}"
            + (f", cell(s) {cells}" if cells else "")
        )


class Checkpoints(NamedTuple):
    """The run's ``checkpoint/`` folder under ``pdir``: the whole state every
    ``every`` chunks (0: never periodically) and on an interrupt; the
    parameters when the run stops, interrupted or finished."""

    pdir: Path
    every: int


def every_chunks(env_steps: int, trainer: Trainer) -> int:
    """A period in env steps as a whole number of chunks, at least one; 0 stays 0 (never)."""
    return max(1, env_steps // trainer.shape.chunk_steps) if env_steps else 0


def checkpoints(cfg: Config, trainer: Trainer, pdir: Path) -> Checkpoints:
    """``checkpoint_every`` (env steps) as chunks (:func:`every_chunks`)."""
    return Checkpoints(pdir, every_chunks(cfg.checkpoint_every, trainer))


def save_checkpoint(cfg: Config, pdir: Path, host: TrainState, chunk: int) -> None:
    """``checkpoint/state.msgpack``; for ``gymnasium:<id>`` also the host envs (``lfjax.host_env``)."""
    if not is_gymnasium(cfg.env):
        save_state(pdir, host, chunk)
        return
    save_host_envs(pdir / "checkpoint", chunk, host.env_state)  # first: a crash after it leaves the previous pair whole
    save_state(pdir, host, chunk)
    prune_host_envs(pdir / "checkpoint", chunk)


def save_run_params(s: Setup, pdir: Path, host: TrainState) -> None:
    """``checkpoint/params.msgpack`` of this process's real runs (the padding dropped)."""
    n = len(s.labels)
    save_params(pdir, jax.tree.map(lambda x: x[:n], host.params), s.cfg, s.trainer, s.labels)


def finish(s: Setup, ck: Checkpoints, carry: Carry) -> TrainState:
    """A finished run's files: its parameters, and (periodic checkpoints on) its final state.
    Returns the state as host numpy."""
    host = to_host(s.layout, carry.state)
    save_run_params(s, ck.pdir, host)
    if ck.every:
        save_checkpoint(s.cfg, ck.pdir, host, s.trainer.shape.num_chunks)
    return host


def _fmt(x: float) -> str:
    return "nan" if not np.isfinite(x) else f"{x:.2f}"


def latest_returns(last: np.ndarray, m: ChunkMetrics) -> np.ndarray:
    """Each run's latest finite ``return_mean`` (a chunk may end no episode: keep the one before)."""
    r = np.asarray(m.return_mean)[: len(last)]
    return np.where(np.isfinite(r), r, last)


class Progress:
    """A tqdm bar of env steps on stderr, with the recent training return (mean over runs)."""

    def __init__(self, s: Setup, start: int, enabled: bool):
        shape = s.trainer.shape
        self.chunk_steps = shape.chunk_steps
        self.last_return = np.full(len(s.labels), np.nan)
        self.bar = tqdm(
            total=shape.total_steps,
            initial=start * shape.chunk_steps,
            unit="step",
            unit_scale=True,
            disable=not enabled,
            file=sys.stderr,
            mininterval=1.0,
            dynamic_ncols=True,
        )

    def update(self, m: ChunkMetrics) -> None:
        self.last_return = latest_returns(self.last_return, m)
        self.bar.update(self.chunk_steps)
        ret = float(np.nanmean(self.last_return)) if np.isfinite(self.last_return).any() else np.nan
        self.bar.set_postfix_str(f"return {_fmt(ret)}")

    def close(self) -> None:
        self.bar.close()


class Evals:
    """The evaluation along a run: every ``every`` chunks (0: never), written by
    ``writer`` (:class:`lfjax.io.store.EvalWriter`); ``seconds`` it took this sitting."""

    def __init__(self, every: int, writer: Any):
        self.every, self.writer, self.seconds = every, writer, 0.0

    def due(self, s: Setup, chunk: int) -> bool:
        """After ``chunk`` chunks, before the last (the final evaluation is the run's own),
        and not yet written (a resumed sitting redoes one its predecessor was stopped in)."""
        steps = chunk * s.trainer.shape.chunk_steps
        ok = self.every and chunk % self.every == 0 and 0 < chunk < s.trainer.shape.num_chunks
        return bool(ok) and self.writer.last_step < steps

    def run(self, s: Setup, carry: Carry) -> None:
        t0 = time.perf_counter()
        ev = evaluate(s, carry, eval_key_data(s, carry.chunk))
        self.writer.write(carry.chunk * s.trainer.shape.chunk_steps, ev, s.labels)
        self.seconds += time.perf_counter() - t0


def evals(cfg: Config, trainer: Trainer, writer: Any) -> Evals:
    """``eval_every`` (env steps) as chunks (:func:`every_chunks`)."""
    return Evals(every_chunks(cfg.eval_every, trainer), writer)


class Hooks(NamedTuple):
    """What :func:`drive` does between chunks and when it stops; each one optional."""

    # (metrics, params, env steps, labels) of this process's runs after each train
    # chunk; raises Diverged to stop the run (check_finite)
    guard: Callable[[ChunkMetrics, Any, int, list[dict]], None] | None = None
    rows: Any = None  # .write(metrics, labels) after each chunk, .close(): lfjax.io.store.MetricsWriter
    checkpoints: Checkpoints | None = None
    evals: Evals | None = None  # after the checkpoint: an interrupt inside an evaluation loses no state
    # .write(env steps, evaluation seconds so far) once a chunk's rows, checkpoint and
    # evaluation are done: lfjax.io.store.ClockWriter
    clock: Any = None
    progress: Progress | None = None
    # after an interrupt, once what could be saved is saved: the carry whose state
    # was checkpointed, or None when the interrupt came inside a chunk's call (state consumed)
    interrupted: Callable[[Carry | None], None] | None = None


@contextlib.contextmanager
def interrupts_held():
    """Hold SIGINT and SIGTERM inside the block and raise KeyboardInterrupt after it.

    A chunk's call donates the state it is given; a KeyboardInterrupt inside the
    call (while it compiles or dispatches) would leave neither the old state nor
    the new one to checkpoint. Held, the signal lands when the new state exists.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    got = []
    held = (signal.SIGINT, signal.SIGTERM)
    before = {s: signal.getsignal(s) for s in held}
    for s in held:
        signal.signal(s, lambda signum, frame: got.append(signum))
    try:
        yield
    finally:
        for s, h in before.items():
            signal.signal(s, h)
    if any(before[s] is not signal.SIG_IGN for s in got):
        raise KeyboardInterrupt


def _close(hooks: Hooks) -> None:
    if hooks.progress is not None:
        hooks.progress.close()
    if hooks.rows is not None:
        hooks.rows.close()


def drive(s: Setup, carry: Carry, hooks: Hooks | None = None) -> Carry:
    """Every chunk from ``carry.chunk`` on, the hooks after each; the last carry.

    On Ctrl-C: the newest state's metrics rows, a checkpoint of it and the
    parameters (with ``hooks.checkpoints``), then ``hooks.interrupted``, then
    the KeyboardInterrupt goes on. On :class:`Diverged` the rows stay as they
    were (the diverged chunk's not among them). Either way and at the end the
    progress bar and the rows are closed.
    """
    hooks = Hooks() if hooks is None else hooks
    shape = s.trainer.shape
    labels = s.labels
    written = carry.chunk  # chunks whose metrics rows are written
    pending = None  # metrics of the chunk `carry` has just finished, not yet written
    try:
        if hooks.evals is not None and hooks.evals.due(s, carry.chunk):  # resumed where one was stopped
            with interrupts_held():  # it compiles, as the evaluations in the loop do
                hooks.evals.run(s, carry)
        while carry.chunk < shape.num_chunks:
            # `carry.state` is donated: from the chunk's call on only its result exists,
            # and the rows, checkpoint and evaluation after it wait on (or compile) device
            # work; an interrupt is held through all of it and raised once the iteration
            # is done, never inside jax (there it has left a data-sharded run's process to
            # crash at exit with nothing saved)
            with interrupts_held():
                carry, pending = step(s, carry)
                m = sharding.local(s.layout, pending)
                if hooks.guard is not None and carry.chunk > shape.warmup_chunks:
                    params = sharding.local(s.layout, carry.state.params)
                    hooks.guard(m, params, carry.chunk * shape.chunk_steps, labels)
                if hooks.rows is not None:
                    hooks.rows.write(m, labels)
                written, pending = carry.chunk, None
                ck = hooks.checkpoints
                if ck is not None and ck.every and carry.chunk % ck.every == 0 and carry.chunk < shape.num_chunks:
                    save_checkpoint(s.cfg, ck.pdir, to_host(s.layout, carry.state), carry.chunk)
                if hooks.evals is not None and hooks.evals.due(s, carry.chunk):
                    hooks.evals.run(s, carry)
                if hooks.clock is not None:
                    along = hooks.evals.seconds if hooks.evals is not None else 0.0
                    hooks.clock.write(carry.chunk * shape.chunk_steps, along)
                if hooks.progress is not None:
                    hooks.progress.update(m)
    except KeyboardInterrupt:
        _interrupted(s, carry, written, pending, hooks)
        raise
    except Diverged:
        _close(hooks)
        raise
    _close(hooks)
    return carry


def _interrupted(s: Setup, carry: Carry, written: int, pending: ChunkMetrics | None, hooks: Hooks) -> None:
    """Save what an interrupt left: nothing if it came inside a chunk's call (that
    consumed the state; the last periodic checkpoint stands), else the newest state."""
    if hooks.progress is not None:
        hooks.progress.close()
    if any(x.is_deleted() for x in jax.tree.leaves(carry.state)):
        if hooks.rows is not None:
            hooks.rows.close()
        if hooks.interrupted is not None:
            hooks.interrupted(None)
        return
    # `carry` is the latest: the one a chunk was given, or the one it returned
    if hooks.rows is not None:
        if carry.chunk > written and pending is not None:  # its metrics row first, as after every chunk
            hooks.rows.write(sharding.local(s.layout, pending), s.labels)
        hooks.rows.close()
    ck = hooks.checkpoints
    if ck is not None:
        host = to_host(s.layout, carry.state)
        save_checkpoint(s.cfg, ck.pdir, host, carry.chunk)
        save_run_params(s, ck.pdir, host)
    if hooks.interrupted is not None:
        hooks.interrupted(carry)
