"""TensorBoard output (``tensorboard=true``): every ``metrics.csv`` row as scalars.

``out/tb/<run>/`` holds one event file per run (``seed0``, ``seed1``, ...; with a
sweep ``point0-seed0``, ...), so TensorBoard overlays the runs on one chart per
tag. A row's values go under these tags, at ``global_step`` = the run's env steps:

- ``train/episodes``, ``train/return_mean``, ``train/length_mean``, ``train/epsilon``;
- ``loss/cell<l>``, ``q_mean/cell<l>``, ``h_norm/cell<l>`` (one per cell);
- ``perf/steps_per_second``: env steps of all this process's runs per second of
  wall clock since the previous row (the first row's includes compilation), as
  ``summary.json``'s ``steps_per_second``.

A value the CSV has as ``nan`` (a log interval in which no episode ended) is
written as ``nan`` too. Written with ``tensorboardX`` (the optional extra
``pip install -e ".[tensorboard]"``, which also brings ``tensorboard`` to view
them: ``tensorboard --logdir out/tb``). On resume, each run's writer purges the
events past the checkpoint (``purge_step``), as ``metrics.csv`` drops its rows.
"""

from __future__ import annotations

import time
from pathlib import Path

from lfjax.errors import ConfigError

INSTALL_HINT = 'tensorboard=true needs tensorboardX: pip install -e ".[tensorboard]" (or pip install tensorboardX)'


def summary_writer_class():
    """``tensorboardX.SummaryWriter``, or :class:`ConfigError` with the install line."""
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        raise ConfigError(INSTALL_HINT) from None
    return SummaryWriter


def run_dir_name(label: dict) -> str:
    """``{"seed": 1}`` -> ``seed1``; ``{"point": 2, "lr": 1e-4, "seed": 0}`` -> ``point2-seed0``."""
    parts = [f"point{label['point']}"] if "point" in label else []
    return "-".join(parts + [f"seed{label['seed']}"])


def tag(column: str) -> str:
    """The TensorBoard tag of a ``metrics.csv`` column."""
    for group in ("loss", "q_mean", "h_norm"):
        if column.startswith(f"{group}_cell"):
            return f"{group}/{column[len(group) + 1 :]}"
    return f"train/{column}"


class TensorBoardWriter:
    """One ``tensorboardX.SummaryWriter`` per run of this process, under ``root``.

    ``write(rows)`` takes the rows :class:`lfjax.io.store.MetricsWriter` writes
    (dicts keyed by its columns, one per run, in ``labels``' order).
    ``resume_step``: the env step of the checkpoint resumed from; events of
    later steps, written before the run stopped, are purged.
    """

    def __init__(self, root: Path, labels: list[dict], label_cols: list[str], resume_step: int | None = None):
        SummaryWriter = summary_writer_class()
        self.label_cols = set(label_cols) | {"env_steps"}
        purge = None if resume_step is None else resume_step + 1
        # tensorboardX names a file by the second it was opened: a resumed run's
        # file must not reuse (overwrite) an earlier one's name, and must sort after it
        suffix = f".from{purge or 0:012d}"
        self.writers = [
            SummaryWriter(
                logdir=str(Path(root) / run_dir_name(lab)), purge_step=purge, flush_secs=10, filename_suffix=suffix
            )
            for lab in labels
        ]
        self.t_last = time.time()
        self.steps_last = None if resume_step is None else resume_step

    def write(self, rows: list[dict]) -> None:
        if not rows:
            return
        now = time.time()
        step = int(rows[0]["env_steps"])
        since = step - (self.steps_last or 0)
        sps = since * len(rows) / max(now - self.t_last, 1e-9)
        self.t_last, self.steps_last = now, step
        for w, row in zip(self.writers, rows, strict=True):
            s = int(row["env_steps"])
            for col, v in row.items():
                if col not in self.label_cols:
                    w.add_scalar(tag(col), float(v), s)
            w.add_scalar("perf/steps_per_second", sps, s)

    def flush(self) -> None:
        for w in self.writers:
            w.flush()

    def close(self) -> None:
        for w in self.writers:
            w.close()
