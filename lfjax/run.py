"""The command line: ``python -m lfjax.train key=value ...``.

The edge of a run: parses and validates once, prepares the output folder, has
:mod:`lfjax.drivers.driver` drive the chunks (``jit(shard_map(vmap(chunk)))`` over the
runs, one call per chunk) with the CLI's hooks between them (progress, metrics
rows, checkpoints, the divergence guard, what an interrupt prints), then
evaluates, writes the summary, prints and returns the exit code. The numbers
are the same as those of the pure ``make_train(cfg)(key)``.
"""

from __future__ import annotations

import datetime
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np

from lfjax.agents import make_agent
from lfjax.agents.accounting import accounting, lf_accounting
from lfjax.config import (
    Config,
    ConfigError,
    make_config,
    parse_duration,
    parse_overrides,
    run_shape,
    split_time_limit,
    wants_help,
)
from lfjax.drivers import driver
from lfjax.drivers.driver import check_finite
from lfjax.drivers.sharding import initialize_from_env, resolve_data_shards
from lfjax.envs import make_env
from lfjax.errors import Diverged
from lfjax.io.store import (
    ClockWriter,
    EvalWriter,
    MetricsWriter,
    _mean,
    atomic_write_text,
    summarize_grid,
    train_returns,
)
from lfjax.io.tb import TensorBoardWriter, summary_writer_class
from lfjax.merge import merge, missing_shards

USAGE = """usage: python -m lfjax.train [key=value ...]

  env=breakout|asterix|freeway|space_invaders|seaquest|cartpole|acrobot|mountain_car
  agent=lf|ad|dqn|dqn_minatar   preset=cpu|paper   total_steps=N   num_seeds=N
  seed=N   out=DIR   data_shards=auto|N (auto: 2 for one seed on a 2+ core CPU)
  and every field of lfjax.config.Config (see README).
  time_limit=90m|2h|SECONDS: end this sitting after that long as kill -TERM does
  (a checkpoint at the end of the running chunk; continue with resume=OUT).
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
# The run
# ---------------------------------------------------------------------------


def process_dir(out: Path) -> Path:
    """Where this process writes: ``out`` itself, or ``out/process-<i>`` under jax.distributed."""
    return out / f"process-{jax.process_index()}" if jax.process_count() > 1 else out


def label_columns(cfg: Config) -> list[str]:
    return (["point"] + [n for n, _ in cfg.sweep] + ["seed"]) if cfg.sweep else ["seed"]


def matched_params(s: driver.Setup) -> int | None:
    """For ``agent=dqn``: the parameter count of the LF net its widths are matched to."""
    if s.cfg.agent != "dqn":
        return None
    return lf_accounting(s.cfg, s.trainer.env.obs_dim, s.trainer.env.num_actions).num_params


def announce(s: driver.Setup, out: Path) -> None:
    """The lines a run starts with: what runs where, and any setting the run shape changed."""
    cfg, trainer, layout = s.cfg, s.trainer, s.layout
    shape, agent, mine = trainer.shape, trainer.agent, list(layout.local_runs)
    print(
        f"lfjax: env={cfg.env} ({trainer.env.name}) agent={cfg.agent} preset={cfg.preset} "
        f"seeds={cfg.num_seeds} steps={shape.total_steps} params={agent.num_params} "
        f"cells={agent.num_cells} out={out}",
        flush=True,
    )
    if cfg.sweep or layout.mesh.size > 1:
        print(
            f"lfjax: {s.grid.num_runs} runs ({len(s.grid.points)} grid points x {cfg.num_seeds} seeds) on "
            f"{layout.mesh.size} device(s), {jax.process_count()} process(es); this process runs "
            f"{mine[0] if mine else '-'}..{mine[-1] if mine else '-'}"
            + (f"; padded to {layout.padded}" if layout.padded != s.grid.num_runs else "")
            + (
                f"; data_shards={layout.data_shards}: each run's envs, "
                + ("replay and batch" if cfg.learner == "replay" else "rollout and minibatches")
                + f" split over {layout.data_shards} devices"
                if layout.data_shards > 1
                else ""
            ),
            flush=True,
        )
    if cfg.agent == "dqn":
        print(
            f"lfjax: dqn has {agent.num_params} parameters, the LF net it is matched to {matched_params(s)}", flush=True
        )
    if shape.total_steps != cfg.total_steps:
        print(
            f"lfjax: total_steps rounded to {shape.total_steps} "
            f"(a multiple of the {shape.chunk_steps}-step log interval)",
            flush=True,
        )


def interrupted_line(out: Path, saved: bool) -> str:
    """What an interrupted run says it left: ``saved`` the newest state, or not
    (the interrupt came inside the chunk call that consumed it)."""
    if saved:
        return f"lfjax: interrupted; checkpoint, metrics and parameters are in {out} (resume={out})"
    return (
        f"lfjax: interrupted while a chunk was being dispatched; {out} keeps its last periodic "
        f"checkpoint (if any) and the metrics up to it (resume={out})"
    )


def cli_hooks(s: driver.Setup, out: Path, pdir: Path, start: int, resume: bool) -> driver.Hooks:
    """The CLI's hooks between chunks: ``metrics.csv`` (and TensorBoard), checkpoints,
    ``clock.csv``, the progress bar, the divergence guard, and a line on stderr after an interrupt."""
    cfg, shape = s.cfg, s.trainer.shape
    resume_step = start * shape.chunk_steps if resume else None
    tb = None
    if cfg.tensorboard:
        tb = TensorBoardWriter(out / "tb", s.labels, label_columns(cfg), resume_step)
    keep = start * len(s.labels) if resume else None  # resume: the checkpoint's rows, not those written after it
    rows = MetricsWriter(
        pdir / "metrics.csv", s.trainer.agent.num_cells, label_columns(cfg), keep_rows=keep, tensorboard=tb
    )
    evals = None
    if cfg.eval_every:
        writer = EvalWriter(pdir / "evals.csv", label_columns(cfg), s.trainer.head_names, resume_step)
        evals = driver.evals(cfg, s.trainer, writer)
    return driver.Hooks(
        guard=check_finite,  # looked up here, at the call: a test may replace lfjax.run.check_finite
        rows=rows,
        checkpoints=driver.checkpoints(cfg, s.trainer, pdir),
        evals=evals,
        progress=driver.Progress(s, start, cfg.progress),
        clock=ClockWriter(pdir / "clock.csv"),
        interrupted=lambda carry: print(interrupted_line(out, carry is not None), file=sys.stderr),
    )


class Times(NamedTuple):
    """A sitting's clock: ``time.time()`` when run() began, and the seconds of its two phases."""

    start: float
    train_seconds: float  # the chunks' (evaluations along the run not counted)
    eval_seconds: float
    eval_along_seconds: float = 0.0  # eval_every's evaluations


def summarize(s: driver.Setup, pdir: Path, ev, host, start: int, times: Times) -> dict:
    """``summary.json`` of this process's runs: ``ev`` their evaluation and ``host`` their
    final state (numpy rows), ``start`` the chunk this sitting resumed from."""
    cfg, trainer, grid, layout = s.cfg, s.trainer, s.grid, s.layout
    shape, labels = trainer.shape, s.labels
    n_mine = len(labels)
    returns = np.asarray(ev.returns)[:n_mine]  # [R, P, episodes]
    per_head = {name: [float(x) for x in returns[:, p].mean(-1)] for p, name in enumerate(trainer.head_names)}
    greedy = [float(x) for x in np.asarray(ev.greedy_returns)[:n_mine].mean(-1)]
    train_ret = train_returns(pdir / "metrics.csv", n_mine) if n_mine else []
    acc = accounting(cfg, trainer.env)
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
        num_params=trainer.agent.num_params,
        num_params_lf_matched=matched_params(s),
        forward_macs=acc.forward_macs,
        update_macs=acc.update_macs,
        # env steps of this process's runs per second of training in this sitting (compile included)
        steps_per_second=(shape.num_chunks - start) * shape.chunk_steps * n_mine / times.train_seconds,
        resumed_from_step=start * shape.chunk_steps,
        wall_seconds=time.time() - times.start,
        train_seconds=times.train_seconds,
        eval_seconds=times.eval_seconds,
        eval_along_seconds=times.eval_along_seconds,
        num_updates=int(np.asarray(host.num_updates)[0]),
        jax_version=jax.__version__,
        device=str(jax.devices()[0]),
        num_devices=layout.mesh.size,
        num_processes=jax.process_count(),
    )
    if cfg.sweep:
        summary["sweep"] = summarize_grid(grid.points, labels, per_head["act"], train_ret)
    return summary


def result_line(cfg: Config, summary: dict, pdir: Path) -> str:
    per = "run" if cfg.sweep else "seed"
    train_ret, final, greedy = summary["train_return"], summary["final_return"], summary["greedy_return"]
    return (
        f"lfjax: train_return per {per} {[round(x, 2) for x in train_ret]} (training episodes of the last 5% of "
        f"steps); final_return {[round(x, 2) for x in final]} (mean {summary['final_return_mean']:.2f} "
        f"over {cfg.eval_episodes} episodes, eps {cfg.eval_epsilon}); greedy {[round(x, 2) for x in greedy]}; "
        f"{summary['wall_seconds']:.0f}s; outputs in {pdir}"
    )


class StoppedFinished(KeyboardInterrupt):
    """A stop that landed after the run had trained to its end and written its summary:
    a driver of several runs still stops there, but this run has nothing to resume."""


def run(cfg: Config, out: Path, resume: bool = False) -> dict:
    """Train ``cfg``'s runs into ``out`` (from its checkpoint if ``resume``); the summary.

    Raises KeyboardInterrupt after leaving a checkpoint (:class:`StoppedFinished`
    when the run had finished), and :class:`Diverged`
    after keeping the metrics so far and the last good checkpoint.
    """
    t_start = time.time()
    pdir = process_dir(out)
    try:
        # the setup traces and the first state compiles for seconds: an interrupt then
        # lands after them, not inside jax
        with driver.interrupts_held():
            s = driver.setup(cfg)
            pdir.mkdir(parents=True, exist_ok=True)
            announce(s, out)
            carry = driver.resumed(s, pdir) if resume else driver.initial(s)
    except KeyboardInterrupt:
        print(f"lfjax: interrupted before the first chunk; nothing trained, {out} left as it was", file=sys.stderr)
        raise
    if not resume and jax.process_index() == 0:  # only now: a run directory with a config can be resumed
        atomic_write_text(out / "config.json", cfg.to_json())
    start = carry.chunk
    if resume:
        print(f"lfjax: resuming {out} after {start * s.trainer.shape.chunk_steps} env steps", flush=True)
    hooks = cli_hooks(s, out, pdir, start, resume)
    t_train = time.time()
    carry = driver.drive(s, carry, hooks)
    along = hooks.evals.seconds if hooks.evals is not None else 0.0
    train_seconds = time.time() - t_train - along
    try:
        # the final evaluation compiles (and on a data-sharded run an interrupt inside jax
        # has crashed the process): a run trained to its end is summarised before it stops
        with driver.interrupts_held():
            host = driver.finish(s, hooks.checkpoints, carry)
            t_eval = time.time()
            ev = driver.evaluate(s, carry)
            eval_seconds = time.time() - t_eval
            if hooks.evals is not None:  # the curve ends at the final evaluation
                hooks.evals.writer.write(s.trainer.shape.total_steps, ev, s.labels)
            summary = summarize(s, pdir, ev, host, start, Times(t_start, train_seconds, eval_seconds, along))
            atomic_write_text(pdir / "summary.json", json.dumps(summary, indent=2))
            print(result_line(cfg, summary, pdir), flush=True)
    except KeyboardInterrupt:
        print(
            f"lfjax: interrupted after the final evaluation; the run is finished, its summary is in {pdir}",
            file=sys.stderr,
        )
        raise StoppedFinished from None
    if jax.process_count() > 1:
        try:
            summary = _finish_multiprocess(out)
        except KeyboardInterrupt:
            print(
                f"lfjax: interrupted waiting for the other processes; this one's runs are finished in {pdir}; "
                f"once all are: python -m lfjax.merge {out}",
                file=sys.stderr,
            )
            raise StoppedFinished from None
    return summary


def _finish_multiprocess(out: Path) -> dict | None:
    """Wait for every process; process 0 merges the shards when it can see them all."""
    from jax._src import distributed

    distributed.global_state.client.wait_at_barrier("lfjax_run_done", 3_600_000)
    if jax.process_index() != 0:
        return None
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


def stop_after(seconds: float) -> threading.Event:
    """SIGTERM to this process after ``seconds`` of wall time, so that under
    :func:`graceful_stop_signals` a long command ends as ``kill -TERM`` ends it:
    the chunk in flight returns, the running run checkpoints, the command exits
    (a cluster job's wall-time limit, a session's end). Returns an event set
    once the signal has been sent (to tell this stop from another)."""
    fired = threading.Event()

    def fire():
        fired.set()
        os.kill(os.getpid(), signal.SIGTERM)

    timer = threading.Timer(seconds, fire)
    timer.daemon = True  # a command that ends first is not kept alive by its timer
    timer.start()
    return fired


def graceful_stop_signals() -> None:
    """SIGINT and SIGTERM both raise KeyboardInterrupt (checkpoint, then exit 130),
    also in a process started in the background, which inherits SIGINT ignored."""
    if threading.current_thread() is not threading.main_thread():
        return  # signal handlers can only be set from the main thread

    def stop(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, stop)


def run_cli(argv: list[str]) -> int:
    graceful_stop_signals()
    if wants_help(argv):
        print(USAGE)
        return 0
    try:
        argv, limit = split_time_limit(argv)
        seconds = parse_duration("time_limit", limit) if limit is not None else None
        initialize_from_env()  # LFJAX_COORDINATOR etc.: one process of a multi-host run
        # Past __main__'s split of the CPU (if any): what the backend has decides auto
        cpus = len(jax.devices()) if jax.default_backend() == "cpu" else 0
        overrides = resolve_data_shards(parse_overrides(argv), cpus)
        if overrides.get("resume"):
            cfg, out = resume_config(overrides)
        else:
            cfg, out = make_config(overrides), None
        run_shape(cfg)
        make_agent(cfg, make_env(cfg.env, cfg.sticky_prob, cfg.max_episode_steps))
        if cfg.tensorboard:
            summary_writer_class()  # tensorboardX installed, or one line saying how
        if out is None:
            out = prepare_out_dir(cfg)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    timed_out = stop_after(seconds) if seconds else None
    try:
        run(cfg, out, resume=bool(cfg.resume))
    except StoppedFinished:  # finished and summarised: the command did all it was asked
        return 0
    except KeyboardInterrupt:
        if timed_out is not None and timed_out.is_set():
            print(f"lfjax: time_limit={limit} reached; continue with resume={out}", file=sys.stderr)
        return 130
    except ConfigError as e:  # e.g. a bad checkpoint found on resume
        print(f"error: {e}", file=sys.stderr)
        return 2
    except Diverged as e:
        print(f"error: {e}; metrics so far and the last good checkpoint (if any) are in {out}", file=sys.stderr)
        return 3
    return 0
