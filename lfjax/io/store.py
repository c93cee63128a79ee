"""The files of a run, in their formats: written atomically, read back checked.

- ``checkpoint/params.msgpack`` + ``meta.json``: the parameters of every run
  (runs on the leading axis), what :mod:`lfjax.io.policy` loads;
- ``checkpoint/state.msgpack``: the whole training state, what resume reads;
- ``metrics.csv``: one row per (run, chunk);
- ``clock.csv``: when each chunk ended, one row per (sitting, chunk);
- the per-grid-point summary of a sweep.

The chunk driver (:mod:`lfjax.drivers.driver`), the CLI (:mod:`lfjax.run`), policy
loading (:mod:`lfjax.io.policy`) and :mod:`lfjax.merge` all read and write
through here; it imports none of them.
"""

from __future__ import annotations

import csv
import json
import os
import time
from pathlib import Path

import numpy as np

from lfjax.config import Config, ConfigError

# 2: LF's w_q stored input-major [W_in, A, W_out]; loop/fused keep per-cell parameters.
FORMAT_VERSION = 2


def atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


# ---------------------------------------------------------------------------
# Checkpoints
# ---------------------------------------------------------------------------


class CheckpointError(ConfigError):
    """A checkpoint that is missing, truncated or does not fit the run's config."""


def restore_msgpack(path: Path, target):
    """``target``-shaped pytree from a flax-msgpack file; :class:`CheckpointError`
    if the file is unreadable (truncated, foreign) or its arrays do not fit."""
    import jax
    from flax import serialization

    try:
        got = serialization.from_bytes(target, path.read_bytes())
    except Exception as e:  # msgpack raises several types on truncated data
        raise CheckpointError(f"checkpoint {path} is unreadable ({type(e).__name__}); it may be truncated") from None
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(target), strict=True):
        if np.shape(a) != np.shape(b):
            raise CheckpointError(f"checkpoint {path} does not fit this config (array {np.shape(a)} vs {np.shape(b)})")
    return got


def save_params(out: Path, params, cfg: Config, trainer, labels: list[dict]) -> None:
    """``checkpoint/params.msgpack`` (runs on the leading axis) + ``meta.json``."""
    from flax import serialization

    ck = out / "checkpoint"
    ck.mkdir(exist_ok=True)
    atomic_write_bytes(ck / "params.msgpack", serialization.to_bytes(params))
    meta = dict(
        format_version=FORMAT_VERSION,
        env=cfg.env,
        agent=cfg.agent,
        num_seeds=cfg.num_seeds,
        runs=labels,
        num_cells=trainer.agent.num_cells,
        head_names=list(trainer.head_names),
        num_params=trainer.agent.num_params,
    )
    atomic_write_text(ck / "meta.json", json.dumps(meta, indent=2))


def save_state(out: Path, host, chunk: int) -> None:
    """The whole training state after ``chunk`` chunks, in one atomic file.

    ``host``: this process's rows as numpy, key as key data (:func:`lfjax.drivers.driver.to_host`).
    The chunk count is inside the payload, so a crash between two writes can
    never pair a state with the wrong position.
    """
    from flax import serialization

    payload = {"format_version": FORMAT_VERSION, "chunk": chunk, "state": host}
    (out / "checkpoint").mkdir(exist_ok=True)
    atomic_write_bytes(out / "checkpoint" / "state.msgpack", serialization.to_bytes(payload))


def load_state(out: Path, host_template):
    """(host state, chunks done) from ``out/checkpoint/state.msgpack``; the template is a fresh host state."""
    path = out / "checkpoint" / "state.msgpack"
    if not path.is_file():
        raise CheckpointError(f"resume={str(out)!r}: no checkpoint/state.msgpack (run with checkpoint_every=N)")
    target = {"format_version": FORMAT_VERSION, "chunk": 0, "state": host_template}
    _upgrade_checkpoint(path, host_template)
    payload = restore_msgpack(path, target)
    if int(payload["format_version"]) != FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint format_version={payload['format_version']}; this lfjax reads {FORMAT_VERSION}"
        )
    return payload["state"], int(payload["chunk"])


def _upgrade_checkpoint(path: Path, host_template) -> None:
    """Bring a checkpoint of an older lfjax up to date, in place, atomically:

    - written before sweeps existed, it has no ``hyper`` in the state: add the
      config's values (what those runs used);
    - a Seaquest run's, written before :mod:`lfjax.seaquest`, holds gymnax's
      100-row entity buffers: keep their live rows, the ones lfjax's buffers hold
      (the rows past those are empty in every state the game can reach).
    """
    from flax import serialization

    try:
        raw = serialization.msgpack_restore(path.read_bytes())
    except Exception:
        return  # restore_msgpack reports unreadable files
    state = raw.get("state") if isinstance(raw, dict) else None
    if not isinstance(state, dict):
        return
    changed = False
    if "hyper" not in state:
        state["hyper"] = serialization.to_state_dict(host_template.hyper)
        changed = True
    changed |= _trim_entity_buffers(state, serialization.to_state_dict(host_template))
    if changed:
        atomic_write_bytes(path, serialization.msgpack_serialize(raw))


def _trim_entity_buffers(saved: dict, template: dict) -> bool:
    """Cut Seaquest entity buffers in ``saved`` to ``template``'s rows where the rows
    cut are all zero (anything else stays, for restore_msgpack to report); whether any was cut."""
    from lfjax.seaquest import CAPACITY

    changed = False
    for name, value in saved.items():
        want = template.get(name) if isinstance(template, dict) else None
        if isinstance(value, dict):
            changed |= _trim_entity_buffers(value, want if isinstance(want, dict) else {})
        elif name in CAPACITY and want is not None and np.ndim(value) == np.ndim(want) >= 2:
            rows = np.shape(want)[-2]
            same_else = np.shape(value)[:-2] == np.shape(want)[:-2] and np.shape(value)[-1] == np.shape(want)[-1]
            if same_else and np.shape(value)[-2] > rows and not np.any(np.asarray(value)[..., rows:, :]):
                saved[name] = np.asarray(value)[..., :rows, :]
                changed = True
    return changed


# ---------------------------------------------------------------------------
# Metrics and summaries
# ---------------------------------------------------------------------------


class MetricsWriter:
    """``metrics.csv``: one row per (run, chunk), appended as chunks finish.

    A run is a seed, or with a sweep a (grid point, seed): the leading columns
    are the run's label (``seed``; or ``point``, the swept values, ``seed``).
    """

    def __init__(
        self, path: Path, num_cells: int, label_cols: list[str], keep_rows: int | None = None, tensorboard=None
    ):
        """``keep_rows``: resume, keeping that many data rows (those of the checkpoint).
        ``tensorboard``: a :class:`lfjax.io.tb.TensorBoardWriter` that gets every row too."""
        self.label_cols = label_cols
        self.tensorboard = tensorboard
        self.cols = label_cols + ["env_steps", "episodes", "return_mean", "length_mean", "epsilon"]
        self.cols += [f"loss_cell{i}" for i in range(num_cells)]
        self.cols += [f"q_mean_cell{i}" for i in range(num_cells)]
        self.cols += [f"h_norm_cell{i}" for i in range(num_cells)]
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

    def rows(self, m, labels: list[dict]) -> list[dict]:
        """The rows of a chunk, ``{column: value}``, one per label."""
        m = {k: np.asarray(v) for k, v in m._asdict().items()}
        out = []
        for i, label in enumerate(labels):
            row = [label[c] for c in self.label_cols] + [int(m["env_steps"][i]), int(m["episodes"][i])]
            row += [float(m[k][i]) for k in ("return_mean", "length_mean", "epsilon")]
            row += [float(x) for x in m["loss"][i]] + [float(x) for x in m["q_mean"][i]]
            row += [float(x) for x in m["h_norm"][i]]
            out.append(dict(zip(self.cols, row, strict=True)))
        return out

    def write(self, m, labels: list[dict]) -> None:
        """``m``: ChunkMetrics of this process's runs (numpy rows); ``labels``: one per row written."""
        rows = self.rows(m, labels)
        for row in rows:
            self.w.writerow(row.values())
        self.f.flush()
        if self.tensorboard is not None:
            self.tensorboard.write(rows)

    def close(self) -> None:
        self.f.close()
        if self.tensorboard is not None:
            self.tensorboard.close()


class ClockWriter:
    """``clock.csv``: the wall clock of a run's chunks, one row per chunk and sitting:
    ``sitting`` (1, then one more per resume), ``env_steps`` (of each run, after the
    chunk), ``seconds`` since this sitting's first chunk began (its compile, the
    checkpoints and the evaluations along the run included) and ``eval_seconds``,
    the part of them spent in those evaluations.

    Apart from ``metrics.csv`` because a clock is not reproducible: the same seed
    gives the same metrics file on every machine, and a different clock. Rows are
    only appended, never trimmed on resume: chunks a resume redoes took real time,
    and each sitting's rows are its own (``read_clock`` gives them back).
    """

    cols = ("sitting", "env_steps", "seconds", "eval_seconds")

    def __init__(self, path: Path):
        self.path = path
        old = read_clock(path) if path.exists() else []
        self.sitting = max((r["sitting"] for r in old), default=0) + 1
        if not old:
            with open(path, "w", newline="") as f:
                csv.writer(f).writerow(self.cols)
        self.t0 = time.perf_counter()

    def write(self, env_steps: int, eval_seconds: float = 0.0) -> None:
        row = [self.sitting, env_steps, round(time.perf_counter() - self.t0, 3), round(eval_seconds, 3)]
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerow(row)


def read_clock(path: Path) -> list[dict]:
    """``clock.csv`` back as rows of ``{column: value}`` (numbers as numbers)."""
    with open(path, newline="") as f:
        return [{k: _number(v) for k, v in r.items()} for r in csv.DictReader(f)]


class EvalWriter:
    """``evals.csv``: the evaluation along a run (``eval_every``), one row per
    (point, run, head); the run's label columns, then ``env_steps``, ``head``
    (the summary's head names, and ``greedy``: the acting head at epsilon 0),
    ``return_mean`` over the episodes, ``episodes`` and ``capped`` (episodes cut
    at ``eval_max_steps``). Appended a point at a time, so a run that dies keeps
    every point before it.
    """

    def __init__(self, path: Path, label_cols: list[str], head_names: tuple[str, ...], resume_step: int | None = None):
        """``resume_step``: resume, keeping the rows of points at or before that env step."""
        self.path = path
        self.label_cols = label_cols
        self.head_names = tuple(head_names)
        self.cols = label_cols + ["env_steps", "head", "return_mean", "episodes", "capped"]
        kept = []
        if resume_step is not None and path.exists():
            with open(path, newline="") as f:
                kept = [r for r in csv.DictReader(f) if int(r["env_steps"]) <= resume_step]
        self.last_step = max((int(r["env_steps"]) for r in kept), default=-1)
        with open(path, "w", newline="") as f:
            w = csv.DictWriter(f, self.cols)
            w.writeheader()
            w.writerows(kept)

    def write(self, env_steps: int, ev, labels: list[dict]) -> None:
        """``ev``: the EvalResult of this process's runs (numpy rows; padding beyond ``labels`` dropped)."""
        returns, capped = np.asarray(ev.returns), np.asarray(ev.capped)  # [R, P, episodes]
        greedy, greedy_capped = np.asarray(ev.greedy_returns), np.asarray(ev.greedy_capped)  # [R, episodes]
        rows = []
        for i, label in enumerate(labels):
            per_head = [(h, returns[i, p], capped[i, p]) for p, h in enumerate(self.head_names)]
            for head, r, c in [*per_head, ("greedy", greedy[i], greedy_capped[i])]:
                row = [label[k] for k in self.label_cols]
                rows.append(row + [env_steps, head, float(r.mean()), r.size, int(c.sum())])
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerows(rows)
        self.last_step = env_steps


def read_evals(path: Path) -> list[dict]:
    """``evals.csv`` back as rows of ``{column: value}`` (numbers as numbers)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        for k in r:
            if k != "head":
                r[k] = _number(r[k])
    return rows


def _number(text: str) -> int | float:
    try:
        return int(text)
    except ValueError:
        return float(text)


def read_metrics(path: Path, num_runs: int) -> dict[str, np.ndarray]:
    """``metrics.csv`` back as ``{column: [runs, chunks]}`` (rows are chunk-major, runs in order)."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    header, body = rows[0], rows[1:]
    if num_runs < 1 or len(body) % num_runs:
        raise ValueError(f"{path}: {len(body)} rows is not a whole number of chunks of {num_runs} runs")
    cols = {}
    for j, name in enumerate(header):
        try:
            a = np.array([float(r[j]) for r in body], np.float64)
        except ValueError:
            continue  # a label column that is not numeric
        cols[name] = a.reshape(-1, num_runs).T
    return cols


def train_returns(path: Path, num_runs: int) -> list[float]:
    """Per run: the paper's metric (:func:`lfjax.train.tail_return`) from ``metrics.csv``."""
    from lfjax.learners.trainer import tail_return

    m = read_metrics(path, num_runs)
    return [float(x) for x in tail_return(m["episodes"], m["return_mean"])]


def _mean(xs) -> float:
    xs = [x for x in xs if np.isfinite(x)]
    return float(np.mean(xs)) if xs else float("nan")


def summarize_grid(points: list[dict], labels: list[dict], final: list[float], train: list[float]) -> list[dict]:
    """Per grid point: its values, and the final (eval) and training return of each of its seeds."""
    out = []
    for p, values in enumerate(points):
        mine = [i for i, lab in enumerate(labels) if lab.get("point", 0) == p]
        rets, trs = [final[i] for i in mine], [train[i] for i in mine]
        out.append(
            dict(
                point=p,
                **values,
                final_return=rets,
                final_return_mean=_mean(rets),
                train_return=trs,
                train_return_mean=_mean(trs),
            )
        )
    return out
