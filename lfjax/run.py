"""The command line: ``python -m lfjax.train key=value ...``.

Parses and validates once, then drives the trainer's chunk functions one
chunk per call (``jit(vmap(chunk))`` over seeds), so that the run shows
progress, writes its metrics as they come, and checkpoints; the numbers are
the same as those of the pure ``make_train(cfg)(key)``.
"""

from __future__ import annotations

import csv
import datetime
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from lfjax.config import Config, ConfigError, make_config, parse_overrides, run_shape

USAGE = """usage: python -m lfjax.train [key=value ...]

  env=breakout|asterix|freeway|space_invaders|seaquest|cartpole|acrobot|mountain_car
  agent=lf|ad|dqn|dqn_minatar   preset=cpu|paper   total_steps=N   num_seeds=N
  seed=N   out=DIR   and every field of lfjax.config.Config (see README).
"""

FORMAT_VERSION = 1


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def atomic_write_text(path: Path, text: str) -> None:
    _atomic_write_bytes(path, text.encode())


def default_out_dir(cfg: Config) -> Path:
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = Path("runs") / f"{cfg.env}-{cfg.agent}-{stamp}"
    out, i = base, 1
    while out.exists():  # never over an earlier run
        out = base.with_name(f"{base.name}-{i}")
        i += 1
    return out


def prepare_out_dir(cfg: Config) -> Path:
    out = Path(cfg.out) if cfg.out else default_out_dir(cfg)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"out={str(out)!r} exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not cfg.overwrite:
        raise ConfigError(
            f"out={str(out)!r} already holds files; pass overwrite=true to replace them, or choose another out"
        )
    out.mkdir(parents=True, exist_ok=True)
    return out


# ---------------------------------------------------------------------------
# Outputs
# ---------------------------------------------------------------------------


class MetricsWriter:
    """``metrics.csv``: one row per (seed, chunk), appended as chunks finish."""

    def __init__(self, path: Path, num_cells: int, keep_rows: int | None = None):
        """``keep_rows``: resume, keeping that many data rows (those of the checkpoint)."""
        self.cols = ["seed", "env_steps", "episodes", "return_mean", "length_mean", "epsilon"]
        self.cols += [f"loss_cell{i}" for i in range(num_cells)]
        self.cols += [f"q_mean_cell{i}" for i in range(num_cells)]
        if keep_rows is None:
            self.f = open(path, "w", newline="")
            self.w = csv.writer(self.f)
            self.w.writerow(self.cols)
        else:
            lines = path.read_text().splitlines(keepends=True) if path.exists() else []
            kept = lines[: 1 + keep_rows] if lines else [",".join(self.cols) + "\n"]
            atomic_write_text(path, "".join(kept))
            self.f = open(path, "a", newline="")
            self.w = csv.writer(self.f)

    def write(self, m, seeds: range) -> None:
        m = {k: np.asarray(v) for k, v in m._asdict().items()}
        for i in seeds:
            row = [i, int(m["env_steps"][i]), int(m["episodes"][i])]
            row += [float(m[k][i]) for k in ("return_mean", "length_mean", "epsilon")]
            row += [float(x) for x in m["loss"][i]] + [float(x) for x in m["q_mean"][i]]
            self.w.writerow(row)
        self.f.flush()

    def close(self) -> None:
        self.f.close()


def save_params(out: Path, params, cfg: Config, trainer) -> None:
    """``checkpoint/params.msgpack`` (seeds on the leading axis) + ``meta.json``."""
    from flax import serialization

    ck = out / "checkpoint"
    ck.mkdir(exist_ok=True)
    _atomic_write_bytes(ck / "params.msgpack", serialization.to_bytes(params))
    meta = dict(
        format_version=FORMAT_VERSION,
        env=cfg.env,
        agent=cfg.agent,
        num_seeds=cfg.num_seeds,
        num_cells=trainer.agent.num_cells,
        head_names=list(trainer.head_names),
        num_params=trainer.agent.num_params,
    )
    atomic_write_text(ck / "meta.json", json.dumps(meta, indent=2))


class Diverged(RuntimeError):
    """A NaN or inf in a loss or parameter; the message names seeds, cells and step."""


def save_state(out: Path, state, chunk: int) -> None:
    """The whole training state after ``chunk`` chunks, in one atomic file.

    The chunk count is inside the payload, so a crash between two writes can
    never pair a state with the wrong position.
    """
    import jax
    from flax import serialization

    host = state._replace(key=jax.random.key_data(state.key))
    payload = {"format_version": FORMAT_VERSION, "chunk": chunk, "state": host}
    (out / "checkpoint").mkdir(exist_ok=True)
    _atomic_write_bytes(out / "checkpoint" / "state.msgpack", serialization.to_bytes(payload))


def load_state(out: Path, template):
    """(state, chunks done) from ``out/checkpoint/state.msgpack``; ``template`` is a fresh state."""
    import jax

    from lfjax.policy import CheckpointError, restore_msgpack

    path = out / "checkpoint" / "state.msgpack"
    if not path.is_file():
        raise CheckpointError(f"resume={str(out)!r}: no checkpoint/state.msgpack (run with checkpoint_every=N)")
    host = template._replace(key=jax.random.key_data(template.key))
    target = {"format_version": FORMAT_VERSION, "chunk": 0, "state": host}
    payload = restore_msgpack(path, target)
    if int(payload["format_version"]) != FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint format_version={payload['format_version']}; this lfjax reads {FORMAT_VERSION}"
        )
    got = payload["state"]
    state = jax.tree.map(lambda x: jax.numpy.asarray(x), got)
    return state._replace(key=jax.random.wrap_key_data(state.key)), int(payload["chunk"])


def check_finite(m, state, step: int) -> None:
    """Raise :class:`Diverged` if a loss or parameter of any seed is NaN or inf."""
    import jax

    loss = np.asarray(m.loss)  # [N, C]
    bad_loss = ~np.isfinite(loss)
    bad_params = np.zeros(loss.shape[0], bool)
    for leaf in jax.tree.leaves(state.params):
        a = np.asarray(leaf).reshape(loss.shape[0], -1)
        bad_params |= ~np.isfinite(a).all(axis=1)
    if bad_loss.any() or bad_params.any():
        seeds = sorted(set(np.nonzero(bad_loss.any(1) | bad_params)[0].tolist()))
        cells = sorted(set(np.nonzero(bad_loss.any(0))[0].tolist()))
        raise Diverged(
            f"diverged at env step {step}: non-finite loss or parameters in seed(s) {seeds}"
            + (f", cell(s) {cells}" if cells else "")
        )


def _fmt(x: float) -> str:
    return "nan" if not np.isfinite(x) else f"{x:.2f}"


# ---------------------------------------------------------------------------
# The run
# ---------------------------------------------------------------------------


def run(cfg: Config, out: Path, resume: bool = False) -> dict:
    import jax

    from lfjax.train import make_trainer, seed_batched, seed_keys, split_run_key

    t_start = time.time()
    trainer = make_trainer(cfg)
    shape = trainer.shape
    if not resume:
        atomic_write_text(out / "config.json", cfg.to_json())
    agent = trainer.agent
    print(
        f"lfjax: env={cfg.env} ({trainer.env.name}) agent={cfg.agent} preset={cfg.preset} "
        f"seeds={cfg.num_seeds} steps={shape.total_steps} params={agent.num_params} "
        f"cells={agent.num_cells} out={out}",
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

    keys = seed_keys(cfg.seed, cfg.num_seeds)
    k_init, k_eval = jax.vmap(split_run_key)(keys)
    fns = seed_batched(trainer)
    state = fns.init(k_init)
    start = 0
    if resume:
        state, start = load_state(out, state)
        print(f"lfjax: resuming {out} after {start * shape.chunk_steps} env steps", flush=True)
    writer = MetricsWriter(out / "metrics.csv", agent.num_cells, keep_rows=start * cfg.num_seeds if resume else None)
    seeds = range(cfg.num_seeds)
    last_return = np.full(cfg.num_seeds, np.nan)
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
    c = start
    try:
        for c in range(start, shape.num_chunks):
            new_state, m = (fns.warmup_chunk if c < shape.warmup_chunks else fns.train_chunk)(state, c)
            jax.block_until_ready(m)
            if c >= shape.warmup_chunks:
                check_finite(m, new_state, (c + 1) * shape.chunk_steps)
            writer.write(m, seeds)  # before the state moves on: resume trims rows past the checkpoint
            state = new_state
            if ck_every and (c + 1) % ck_every == 0 and c + 1 < shape.num_chunks:
                save_state(out, state, c + 1)
            r = np.asarray(m.return_mean)
            last_return = np.where(np.isfinite(r), r, last_return)
            bar.update(shape.chunk_steps)
            ret = float(np.nanmean(last_return)) if np.isfinite(last_return).any() else np.nan
            bar.set_postfix_str(f"return {_fmt(ret)}")
    except KeyboardInterrupt:
        bar.close()
        writer.close()
        # the state after the last finished chunk: resume continues from there
        save_state(out, state, c)
        save_params(out, state.params, cfg, trainer)
        print(f"lfjax: interrupted; checkpoint, metrics and parameters are in {out} (resume={out})", file=sys.stderr)
        raise
    except Diverged:
        bar.close()
        writer.close()
        raise
    bar.close()
    writer.close()
    train_seconds = time.time() - t_train
    save_params(out, state.params, cfg, trainer)
    if ck_every:
        save_state(out, state, shape.num_chunks)

    t_eval = time.time()
    ev = fns.evaluate(state.params, k_eval)
    returns = np.asarray(ev.returns)  # [N, P, episodes]
    eval_seconds = time.time() - t_eval
    per_head = {name: [float(x) for x in returns[:, p].mean(-1)] for p, name in enumerate(trainer.head_names)}
    summary = dict(
        env=cfg.env,
        agent=cfg.agent,
        preset=cfg.preset,
        total_steps=shape.total_steps,
        num_seeds=cfg.num_seeds,
        seed=cfg.seed,
        final_return=per_head["act"],
        final_return_mean=float(np.mean(per_head["act"])),
        eval_episodes=cfg.eval_episodes,
        eval_epsilon=cfg.eval_epsilon,
        eval_capped_episodes=int(np.asarray(ev.capped).sum()),
        eval_return_per_head=per_head,
        num_params=agent.num_params,
        num_params_lf_matched=matched,
        forward_macs=acc.forward_macs,
        update_macs=acc.update_macs,
        # env steps of all seeds per second of training in this sitting (compile included)
        steps_per_second=(shape.num_chunks - start) * shape.chunk_steps * cfg.num_seeds / train_seconds,
        resumed_from_step=start * shape.chunk_steps,
        wall_seconds=time.time() - t_start,
        train_seconds=train_seconds,
        eval_seconds=eval_seconds,
        num_updates=int(np.asarray(state.num_updates)[0]),
        jax_version=jax.__version__,
        device=str(jax.devices()[0]),
    )
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
    print(
        f"lfjax: final_return per seed {[round(x, 2) for x in per_head['act']]} "
        f"(mean {summary['final_return_mean']:.2f} over {cfg.eval_episodes} episodes, "
        f"eps {cfg.eval_epsilon}); {summary['wall_seconds']:.0f}s; outputs in {out}",
        flush=True,
    )
    return summary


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


def run_cli(argv: list[str]) -> int:
    if any(a in ("-h", "--help", "help") for a in argv):
        print(USAGE)
        return 0
    try:
        overrides = parse_overrides(argv)
        if overrides.get("resume"):
            cfg, out = resume_config(overrides)
        else:
            cfg, out = make_config(overrides), None
        run_shape(cfg)
        from lfjax.agents import make_agent
        from lfjax.envs import make_env

        make_agent(cfg, make_env(cfg.env, cfg.sticky_prob, cfg.max_episode_steps))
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
