"""The two published systems lfjax's speed is measured against, run in the same sitting.

Ratios against another system only mean something when both run on one
machine, one after the other, with nothing else running: these machines differ
by up to 3x between sessions. So the throughput benchmark runs the anchors
itself, next to lfjax's rows of the same settings, and never divides by a
figure measured elsewhere.

The anchors live outside lfjax (other people's code, under their own
licences; lfjax never imports them). ``../shared/anchors/setup.sh DIR`` builds
``DIR/venv`` and ``DIR/ad-paper``; point lfjax at them with

    LFJAX_ANCHORS=DIR python -m benchmarks.throughput

and, if the timers (``run_ad_reference.py``, ``run_minatar_dqn.py``) are not in
``../shared/anchors`` beside the repository, ``LFJAX_ANCHOR_TIMERS=FOLDER``.
Without them, the anchor rows say ``skipped`` and why.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path
from typing import NamedTuple

REPO = Path(__file__).resolve().parent.parent
DEFAULT_TIMERS = REPO.parent / "shared" / "anchors"


class Anchors(NamedTuple):
    python: Path  # the anchors venv's interpreter
    ad_src: Path  # the AD reference's source tree (AD_REF_SRC)
    timers: Path  # the folder holding run_ad_reference.py and run_minatar_dqn.py


def find(environ=None) -> tuple[Anchors | None, str]:
    """The anchors if they are installed, else None and a one-line reason."""
    env = os.environ if environ is None else environ
    root = env.get("LFJAX_ANCHORS")
    if not root:
        return None, "LFJAX_ANCHORS is not set (build them with ../shared/anchors/setup.sh DIR, then LFJAX_ANCHORS=DIR)"
    root = Path(root)
    timers = Path(env.get("LFJAX_ANCHOR_TIMERS", DEFAULT_TIMERS))
    need = {
        "venv python": root / "venv" / "bin" / "python",
        "AD reference source": root / "ad-paper" / "src",
        "AD timer": timers / "run_ad_reference.py",
        "MinAtar DQN timer": timers / "run_minatar_dqn.py",
    }
    missing = [f"{what} ({path})" for what, path in need.items() if not path.exists()]
    if missing:
        return None, f"LFJAX_ANCHORS={root}: missing {', '.join(missing)}"
    return Anchors(python=need["venv python"], ad_src=root / "ad-paper", timers=timers), ""


def _run(anchors: Anchors, script: str, args: list[str], timeout_s: float) -> dict:
    env = dict(os.environ, AD_REF_SRC=str(anchors.ad_src))
    env.pop("XLA_FLAGS", None)  # the anchors run with their own defaults
    proc = subprocess.run(
        [str(anchors.python), str(anchors.timers / script), *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=timeout_s,
        check=False,
    )
    lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    if proc.returncode != 0 or not lines:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
        raise RuntimeError(f"{script} {' '.join(args)} failed (rc {proc.returncode}): {tail[0]}")
    return json.loads(lines[-1])


def ad_reference(anchors: Anchors, batch: int, short: int, long: int, timeout_s: float = 1800) -> dict:
    """The AD reference's training phase at its released settings (env steps/s)."""
    args = ["--batch", str(batch), "--short", str(short), "--long", str(long)]
    return _run(anchors, "run_ad_reference.py", args, timeout_s)


def minatar_dqn(anchors: Anchors, threads: int, short: int, long: int, timeout_s: float = 1800) -> dict:
    """The original PyTorch MinAtar DQN (one update per frame), ``threads`` torch threads."""
    args = ["--threads", str(threads), "--short", str(short), "--long", str(long)]
    return _run(anchors, "run_minatar_dqn.py", args, timeout_s)
