"""The command line: ``python -m lfjax.train key=value ...``.

Parses and validates once, then drives the trainer's chunk functions one
chunk per call (``jit(vmap(chunk))`` over seeds), so that the run shows
progress, writes its metrics as they come, and checkpoints; the numbers are
the same as those of the pure ``make_train(cfg)(key)``.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from lfjax.config import Config, ConfigError, make_config, parse_overrides, run_shape
from lfjax.env_names import is_gymnasium
from lfjax.store import (
    MetricsWriter,
    _mean,
    atomic_write_text,
    load_state,
    save_params,
    save_state,
    summarize_grid,
    train_returns,
)

USAGE = """usage: python -m lfjax.train [key=value ...]

  env=breakout|asterix|freeway|space_invaders|seaquest|cartpole|acrobot|mountain_car
  agent=lf|ad|dqn|dqn_minatar   preset=cpu|paper   total_steps=N   num_seeds=N
  seed=N   out=DIR   and every field of lfjax.config.Config (see README).
"""


def default_out_dir(cfg: Config) -> Path:
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = Path("runs") / f"{cfg.env}-{cfg.agent}-{stamp}"
    out, i = base, 1
    while out.exists():  # never over an earlier run
        out = base.with_name(f"{base.name}-{i}")
        i += 1
    return out


def prepare_out_dir(cfg: Config) -> Path:
    import jax

    if jax.process_count() > 1 and not cfg.out:
        raise ConfigError("a multi-process run needs out=DIR (the same on every process)")
    out = Path(cfg.out) if cfg.out else default_out_dir(cfg)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"out={str(out)!r} exists and is not a directory")
    own = process_dir(out)  # under jax.distributed each process checks only its own shard
    if own.is_dir() and any(own.iterdir()) and not cfg.overwrite:
        raise ConfigError(
            f"out={str(out)!r} already holds files; pass overwrite=true to replace them, or choose another out"
        )
    out.mkdir(parents=True, exist_ok=True)
    return out


# ---------------------------------------------------------------------------
# Outputs (their file formats: lfjax.store)
# ---------------------------------------------------------------------------


class Diverged(RuntimeError):
    """A NaN or inf in a loss or parameter; the message names seeds, cells and step."""


def to_host(layout, state):
    """This process's rows of a sharded TrainState as numpy (key as key data)."""
    import jax

    from lfjax import sharding

    return sharding.local(layout, state._replace(key=jax.random.key_data(state.key)))


def from_host(layout, host):
    import jax

    from lfjax import sharding

    state = sharding.from_local(layout, host)
    return state._replace(key=jax.random.wrap_key_data(state.key))


def check_finite(m, params, step: int, labels: list[dict]) -> None:
    """Raise :class:`Diverged` if a loss or parameter of any run is NaN or inf.

    ``m`` and ``params``: numpy rows of this process's runs, one per label.
    """
    import jax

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


def _fmt(x: float) -> str:
    return "nan" if not np.isfinite(x) else f"{x:.2f}"


# ---------------------------------------------------------------------------
# The run
# ---------------------------------------------------------------------------


class RunFns(NamedTuple):
    """The trainer's functions over the sharded run axis (see lfjax.sharding)."""

    init: Any  # (key data [R, 2], Hyper [R]) -> TrainState [R]
    warmup_chunk: Any  # (TrainState [R], chunk index) -> (TrainState, ChunkMetrics [R])
    train_chunk: Any
    evaluate: Any  # (params [R], key data [R, 2]) -> EvalResult [R]


def sharded_fns(trainer, layout) -> RunFns:
    """``jit(shard_map(vmap(...)))`` of the trainer's pieces; keys enter as key data."""
    import jax

    from lfjax import sharding
    from lfjax.trainer import split_run_key

    def init(key_data, hyper):
        k_init, _ = split_run_key(jax.random.wrap_key_data(key_data))
        return trainer.init(k_init, hyper)

    def evaluate(params, key_data):
        _, k_eval = split_run_key(jax.random.wrap_key_data(key_data))
        return trainer.evaluate(params, k_eval)

    # A chunk consumes the state it is given: without donation every call
    # allocates (and the OS zero-fills) a second copy of the replay, which for
    # the cpu preset is ~0.2 GB per seed; on 2 cores that was most of a short
    # chunk's time (benchmarks.throughput, seed scaling).
    return RunFns(
        init=sharding.shard_runs(layout, init, (True, True)),
        warmup_chunk=sharding.shard_runs(layout, trainer.warmup_chunk, (True, False), donate=(0,)),
        train_chunk=sharding.shard_runs(layout, trainer.train_chunk, (True, False), donate=(0,)),
        evaluate=sharding.shard_runs(layout, evaluate, (True, True)),
    )


def run_inputs(cfg: Config, grid, layout):
    """Sharded (key data, hyper) of every run: run r is seed ``grid.seed[r]`` of its point,
    so every grid point sees the same seeds (common random numbers across the grid)."""
    import jax

    from lfjax import sharding
    from lfjax.hyper import Hyper
    from lfjax.trainer import seed_keys

    kd = np.asarray(jax.random.key_data(seed_keys(cfg.seed, cfg.num_seeds)))[grid.seed]
    hyper = Hyper(*(sharding.pad_rows(layout, np.asarray(h)) for h in grid.hyper))
    return sharding.from_global(layout, sharding.pad_rows(layout, kd)), sharding.from_global(layout, hyper)


def process_dir(out: Path) -> Path:
    """Where this process writes: ``out`` itself, or ``out/process-<i>`` under jax.distributed."""
    import jax

    return out / f"process-{jax.process_index()}" if jax.process_count() > 1 else out


def checkpoint_state(cfg: Config, pdir: Path, host, chunk: int) -> None:
    """``checkpoint/state.msgpack``; for ``gymnasium:<id>`` also the host envs (``lfjax.host_env``)."""
    if not is_gymnasium(cfg.env):
        save_state(pdir, host, chunk)
        return
    from lfjax.host_env import prune_host_envs, save_host_envs

    save_host_envs(pdir / "checkpoint", chunk, host.env_state)  # first: a crash after it leaves the previous pair whole
    save_state(pdir, host, chunk)
    prune_host_envs(pdir / "checkpoint", chunk)


def label_columns(cfg: Config) -> list[str]:
    return (["point"] + [n for n, _ in cfg.sweep] + ["seed"]) if cfg.sweep else ["seed"]


def run(cfg: Config, out: Path, resume: bool = False) -> dict:
    import jax

    from lfjax import sharding
    from lfjax.hyper import run_grid
    from lfjax.trainer import make_trainer

    t_start = time.time()
    trainer = make_trainer(cfg)
    shape = trainer.shape
    grid = run_grid(cfg)
    layout = sharding.make_layout(grid.num_runs, cfg.devices)
    pdir = process_dir(out)
    pdir.mkdir(parents=True, exist_ok=True)
    if not resume and jax.process_index() == 0:
        atomic_write_text(out / "config.json", cfg.to_json())
    agent = trainer.agent
    mine = list(layout.local_runs)
    labels = [grid.labels[r] for r in mine]
    print(
        f"lfjax: env={cfg.env} ({trainer.env.name}) agent={cfg.agent} preset={cfg.preset} "
        f"seeds={cfg.num_seeds} steps={shape.total_steps} params={agent.num_params} "
        f"cells={agent.num_cells} out={out}",
        flush=True,
    )
    if cfg.sweep or layout.mesh.size > 1:
        print(
            f"lfjax: {grid.num_runs} runs ({len(grid.points)} grid points x {cfg.num_seeds} seeds) on "
            f"{layout.mesh.size} device(s), {jax.process_count()} process(es); this process runs "
            f"{mine[0] if mine else '-'}..{mine[-1] if mine else '-'}"
            + (f"; padded to {layout.padded}" if layout.padded != grid.num_runs else ""),
            flush=True,
        )
    from lfjax.accounting import accounting, lf_accounting

    acc = accounting(cfg, trainer.env)
    matched = None
    if cfg.agent == "dqn":
        matched = lf_accounting(cfg, trainer.env.obs_dim, trainer.env.num_actions).num_params
        print(f"lfjax: dqn has {agent.num_params} parameters, the LF net it is matched to {matched}", flush=True)
    if shape.total_steps != cfg.total_steps:
        print(
            f"lfjax: total_steps rounded to {shape.total_steps} "
            f"(a multiple of the {shape.chunk_steps}-step log interval)",
            flush=True,
        )

    fns = sharded_fns(trainer, layout)
    key_data, hyper = run_inputs(cfg, grid, layout)
    state = fns.init(key_data, hyper)
    start = 0
    if resume:
        host, start = load_state(pdir, to_host(layout, state))
        if is_gymnasium(cfg.env):  # the host envs, as they were at that checkpoint
            from lfjax.host_env import load_host_envs

            load_host_envs(pdir / "checkpoint", cfg.env, start)
        state = from_host(layout, host)
        print(f"lfjax: resuming {out} after {start * shape.chunk_steps} env steps", flush=True)
    keep = start * len(mine) if resume else None
    tb = None
    if cfg.tensorboard:
        from lfjax.tb import TensorBoardWriter

        tb = TensorBoardWriter(out / "tb", labels, label_columns(cfg), start * shape.chunk_steps if resume else None)
    writer = MetricsWriter(pdir / "metrics.csv", agent.num_cells, label_columns(cfg), keep_rows=keep, tensorboard=tb)
    n_mine = len(mine)
    last_return = np.full(n_mine, np.nan)
    ck_every = max(1, cfg.checkpoint_every // shape.chunk_steps) if cfg.checkpoint_every else 0

    from tqdm import tqdm

    bar = tqdm(
        total=shape.total_steps,
        initial=start * shape.chunk_steps,
        unit="step",
        unit_scale=True,
        disable=not cfg.progress,
        file=sys.stderr,
        mininterval=1.0,
        dynamic_ncols=True,
    )
    t_train = time.time()
    written = start  # chunks whose metrics rows are in metrics.csv
    pending = None  # metrics of the chunk `state` has just finished, not yet written
    try:
        for c in range(start, shape.num_chunks):
            # `state` is donated: from this call on only its result exists, so an
            # interrupt is held until the call has returned it (then raised here)
            with interrupts_held():
                state, pending = (fns.warmup_chunk if c < shape.warmup_chunks else fns.train_chunk)(state, c)
            m = sharding.local(layout, pending)
            if c >= shape.warmup_chunks:
                check_finite(m, sharding.local(layout, state.params), (c + 1) * shape.chunk_steps, labels)
            writer.write(m, labels)
            written, pending = c + 1, None
            if ck_every and (c + 1) % ck_every == 0 and c + 1 < shape.num_chunks:
                checkpoint_state(cfg, pdir, to_host(layout, state), c + 1)
            r = np.asarray(m.return_mean)[:n_mine]
            last_return = np.where(np.isfinite(r), r, last_return)
            bar.update(shape.chunk_steps)
            ret = float(np.nanmean(last_return)) if np.isfinite(last_return).any() else np.nan
            bar.set_postfix_str(f"return {_fmt(ret)}")
    except KeyboardInterrupt:
        bar.close()
        if any(x.is_deleted() for x in jax.tree.leaves(state)):
            # stopped inside the call that consumed the state and before its result arrived
            writer.close()
            print(
                f"lfjax: interrupted while a chunk was being dispatched; {out} keeps its last periodic "
                f"checkpoint (if any) and the metrics up to it (resume={out})",
                file=sys.stderr,
            )
            raise
        # `state` is the latest: the one a chunk was given, or the one it returned
        done = int(np.asarray(sharding.local(layout, state.env_steps))[0]) // shape.chunk_steps
        if done > written and pending is not None:  # its metrics row first, as after every chunk
            writer.write(sharding.local(layout, pending), labels)
        writer.close()
        host = to_host(layout, state)
        checkpoint_state(cfg, pdir, host, done)
        save_params(pdir, jax.tree.map(lambda x: x[:n_mine], host.params), cfg, trainer, labels)
        print(f"lfjax: interrupted; checkpoint, metrics and parameters are in {out} (resume={out})", file=sys.stderr)
        raise
    except Diverged:
        bar.close()
        writer.close()
        raise
    bar.close()
    writer.close()
    train_seconds = time.time() - t_train
    host = to_host(layout, state)
    save_params(pdir, jax.tree.map(lambda x: x[:n_mine], host.params), cfg, trainer, labels)
    if ck_every:
        checkpoint_state(cfg, pdir, host, shape.num_chunks)

    t_eval = time.time()
    ev = sharding.local(layout, fns.evaluate(state.params, key_data))
    returns = np.asarray(ev.returns)[:n_mine]  # [R, P, episodes]
    eval_seconds = time.time() - t_eval
    per_head = {name: [float(x) for x in returns[:, p].mean(-1)] for p, name in enumerate(trainer.head_names)}
    greedy = [float(x) for x in np.asarray(ev.greedy_returns)[:n_mine].mean(-1)]
    train_ret = train_returns(pdir / "metrics.csv", n_mine) if n_mine else []
    summary = dict(
        env=cfg.env,
        agent=cfg.agent,
        preset=cfg.preset,
        total_steps=shape.total_steps,
        num_seeds=cfg.num_seeds,
        seed=cfg.seed,
        num_runs=grid.num_runs,
        runs=labels,
        # the paper's metric: training episodes completed in the last 5% of steps
        train_return=train_ret,
        train_return_mean=_mean(train_ret),
        # the reference's evaluate_policy: eval_episodes episodes at eval_epsilon after training
        final_return=per_head["act"],
        final_return_mean=_mean(per_head["act"]),
        greedy_return=greedy,
        greedy_return_mean=_mean(greedy),
        eval_episodes=cfg.eval_episodes,
        eval_epsilon=cfg.eval_epsilon,
        eval_capped_episodes=int(np.asarray(ev.capped)[:n_mine].sum()),
        greedy_capped_episodes=int(np.asarray(ev.greedy_capped)[:n_mine].sum()),
        eps_anneal_env_steps=[
            shape.warmup_chunks * shape.chunk_steps,
            shape.warmup_chunks * shape.chunk_steps + round(cfg.eps_fraction * shape.total_steps),
        ],
        eval_return_per_head=per_head,
        num_params=agent.num_params,
        num_params_lf_matched=matched,
        forward_macs=acc.forward_macs,
        update_macs=acc.update_macs,
        # env steps of this process's runs per second of training in this sitting (compile included)
        steps_per_second=(shape.num_chunks - start) * shape.chunk_steps * n_mine / train_seconds,
        resumed_from_step=start * shape.chunk_steps,
        wall_seconds=time.time() - t_start,
        train_seconds=train_seconds,
        eval_seconds=eval_seconds,
        num_updates=int(np.asarray(host.num_updates)[0]),
        jax_version=jax.__version__,
        device=str(jax.devices()[0]),
        num_devices=layout.mesh.size,
        num_processes=jax.process_count(),
    )
    if cfg.sweep:
        summary["sweep"] = summarize_grid(grid.points, labels, per_head["act"], train_ret)
    atomic_write_text(pdir / "summary.json", json.dumps(summary, indent=2))
    per = "run" if cfg.sweep else "seed"
    print(
        f"lfjax: train_return per {per} {[round(x, 2) for x in train_ret]} (training episodes of the last 5% of "
        f"steps); final_return {[round(x, 2) for x in per_head['act']]} (mean {summary['final_return_mean']:.2f} "
        f"over {cfg.eval_episodes} episodes, eps {cfg.eval_epsilon}); greedy {[round(x, 2) for x in greedy]}; "
        f"{summary['wall_seconds']:.0f}s; outputs in {pdir}",
        flush=True,
    )
    if jax.process_count() > 1:
        summary = _finish_multiprocess(out)
    return summary


def _finish_multiprocess(out: Path) -> dict | None:
    """Wait for every process; process 0 merges the shards when it can see them all."""
    import jax
    from jax._src import distributed

    distributed.global_state.client.wait_at_barrier("lfjax_run_done", 3_600_000)
    if jax.process_index() != 0:
        return None
    from lfjax.merge import merge, missing_shards

    gone = missing_shards(out, jax.process_count())
    if gone:
        print(f"lfjax: shards {gone} are on other hosts; copy them here, then: python -m lfjax.merge {out}", flush=True)
        return None
    return merge(out)


RESUME_KEYS = {"resume", "progress"}  # what may accompany resume=DIR


def resume_config(overrides: dict) -> tuple[Config, Path]:
    out = Path(overrides["resume"])
    extra = sorted(set(overrides) - RESUME_KEYS)
    if extra:
        raise ConfigError(
            f"resume={str(out)!r} continues that run's own config; drop {', '.join(extra)} "
            "(accepted with resume: progress)"
        )
    path = out / "config.json"
    if not path.is_file():
        raise ConfigError(f"resume={str(out)!r}: no config.json there (not an lfjax run directory)")
    saved = json.loads(path.read_text())
    saved.update({k: v for k, v in overrides.items() if k == "progress"}, resume=str(out), out=str(out))
    return make_config(saved), out


@contextlib.contextmanager
def interrupts_held():
    """Hold SIGINT and SIGTERM inside the block and raise KeyboardInterrupt after it.

    A chunk's call donates the state it is given; a KeyboardInterrupt inside the
    call (while it compiles or dispatches) would leave neither the old state nor
    the new one to checkpoint. Held, the signal lands when the new state exists.
    """
    import signal
    import threading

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


def graceful_stop_signals() -> None:
    """SIGINT and SIGTERM both raise KeyboardInterrupt (checkpoint, then exit 130),
    also in a process started in the background, which inherits SIGINT ignored."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return  # signal handlers can only be set from the main thread

    def stop(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, stop)


def run_cli(argv: list[str]) -> int:
    graceful_stop_signals()
    if any(a in ("-h", "--help", "help") for a in argv):
        print(USAGE)
        return 0
    try:
        from lfjax.sharding import initialize_from_env

        initialize_from_env()  # LFJAX_COORDINATOR etc.: one process of a multi-host run
        overrides = parse_overrides(argv)
        if overrides.get("resume"):
            cfg, out = resume_config(overrides)
        else:
            cfg, out = make_config(overrides), None
        run_shape(cfg)
        from lfjax.agents import make_agent
        from lfjax.envs import make_env

        make_agent(cfg, make_env(cfg.env, cfg.sticky_prob, cfg.max_episode_steps))
        if cfg.tensorboard:
            from lfjax.tb import summary_writer_class

            summary_writer_class()  # tensorboardX installed, or one line saying how
        if out is None:
            out = prepare_out_dir(cfg)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        run(cfg, out, resume=bool(cfg.resume))
    except KeyboardInterrupt:
        return 130
    except ConfigError as e:  # e.g. a bad checkpoint found on resume
        print(f"error: {e}", file=sys.stderr)
        return 2
    except Diverged as e:
        print(f"error: {e}; metrics so far and the last good checkpoint (if any) are in {out}", file=sys.stderr)
        return 3
    return 0
