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

    def __init__(self, path: Path, num_cells: int):
        self.cols = ["seed", "env_steps", "episodes", "return_mean", "length_mean", "epsilon"]
        self.cols += [f"loss_cell{i}" for i in range(num_cells)]
        self.cols += [f"q_mean_cell{i}" for i in range(num_cells)]
        self.f = open(path, "w", newline="")
        self.w = csv.writer(self.f)
        self.w.writerow(self.cols)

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


def _fmt(x: float) -> str:
    return "nan" if not np.isfinite(x) else f"{x:.2f}"


# ---------------------------------------------------------------------------
# The run
# ---------------------------------------------------------------------------


def run(cfg: Config, out: Path) -> dict:
    import jax

    from lfjax.train import make_trainer, seed_keys, split_run_key

    t_start = time.time()
    trainer = make_trainer(cfg)
    shape = trainer.shape
    atomic_write_text(out / "config.json", cfg.to_json())
    agent = trainer.agent
    print(
        f"lfjax: env={cfg.env} ({trainer.env.name}) agent={cfg.agent} preset={cfg.preset} "
        f"seeds={cfg.num_seeds} steps={shape.total_steps} params={agent.num_params} "
        f"cells={agent.num_cells} out={out}",
        flush=True,
    )
    if shape.total_steps != cfg.total_steps:
        print(
            f"lfjax: total_steps rounded to {shape.total_steps} "
            f"(a multiple of the {shape.chunk_steps}-step log interval)",
            flush=True,
        )

    keys = seed_keys(cfg.seed, cfg.num_seeds)
    k_init, k_eval = jax.vmap(split_run_key)(keys)
    state = jax.jit(jax.vmap(trainer.init))(k_init)
    warm = jax.jit(jax.vmap(trainer.warmup_chunk, in_axes=(0, None)))
    train = jax.jit(jax.vmap(trainer.train_chunk, in_axes=(0, None)))
    writer = MetricsWriter(out / "metrics.csv", agent.num_cells)
    seeds = range(cfg.num_seeds)
    last_return = np.full(cfg.num_seeds, np.nan)

    from tqdm import tqdm

    bar = tqdm(
        total=shape.total_steps,
        unit="step",
        unit_scale=True,
        disable=not cfg.progress,
        file=sys.stderr,
        mininterval=1.0,
        dynamic_ncols=True,
    )
    t_train = time.time()
    try:
        for c in range(shape.num_chunks):
            state, m = (warm if c < shape.warmup_chunks else train)(state, c)
            jax.block_until_ready(m)
            writer.write(m, seeds)
            r = np.asarray(m.return_mean)
            last_return = np.where(np.isfinite(r), r, last_return)
            bar.update(shape.chunk_steps)
            bar.set_postfix_str(
                f"return {_fmt(float(np.nanmean(last_return)) if np.isfinite(last_return).any() else np.nan)}"
            )
    except KeyboardInterrupt:
        bar.close()
        writer.close()
        save_params(out, state.params, cfg, trainer)
        print(f"lfjax: interrupted; metrics and the last parameters are in {out}", file=sys.stderr)
        raise
    bar.close()
    writer.close()
    train_seconds = time.time() - t_train
    save_params(out, state.params, cfg, trainer)

    t_eval = time.time()
    ev = jax.jit(jax.vmap(trainer.evaluate))(state.params, k_eval)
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
        # env steps of all seeds per second of training (compile included)
        steps_per_second=shape.total_steps * cfg.num_seeds / train_seconds,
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


def run_cli(argv: list[str]) -> int:
    if any(a in ("-h", "--help", "help") for a in argv):
        print(USAGE)
        return 0
    try:
        cfg = make_config(parse_overrides(argv))
        run_shape(cfg)
        from lfjax.agents import make_agent
        from lfjax.envs import make_env

        make_agent(cfg, make_env(cfg.env, cfg.sticky_prob, cfg.max_episode_steps))
        out = prepare_out_dir(cfg)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        run(cfg, out)
    except KeyboardInterrupt:
        return 130
    return 0
