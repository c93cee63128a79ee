"""``python -m experiments.staleness RUN_DIR [windows=512] [reference=100]``

How stale the stored contexts of a ``context=stored`` replay run are: from the run's
``checkpoint/state.msgpack`` (its replay and parameters), ``windows`` replay windows
per seed, drawn uniformly as the learner draws them, each compared with a burn-in of
``reference`` steps of the current network and with the burn-in of ``context_len``
steps that ``context=burn_in`` would use instead (:mod:`lfjax.agents.staleness`).
Writes ``RUN_DIR/staleness.json``. ``experiments.run`` measures every such run as it
finishes, before it drops the replay-holding state; this command measures a partial
run, or a finished one whose state is still there.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from lfjax.agents.lf import net_spec
from lfjax.agents.staleness import Drift, batch_drift
from lfjax.config import ConfigError, make_config, run_shape
from lfjax.hyper import run_grid
from lfjax.io.policy import params_template
from lfjax.io.store import atomic_write_text
from lfjax.learners.trainer import make_trainer

WINDOWS = 512  # per seed: the drift's mean to ~1/sqrt(512) of its spread
REFERENCE_STEPS = 100  # 10x the burn-in; `half` (50 steps) tells whether it has forgotten its zero start
AGE_BINS = 4  # quarters of the replay, newest first
SAMPLE_SEED = 0  # the windows are drawn with numpy, apart from the run's keys
_CHUNK = 128  # windows per jitted call: bounds the [B, K+1, D] observations in memory


class StalenessError(ConfigError):
    """A run whose contexts cannot be measured; one line."""


def why_not_measurable(cfg) -> str | None:
    """Why a run has no stored contexts to measure, or None."""
    if cfg.learner != "replay":
        return f"learner={cfg.learner} keeps no replay"
    if cfg.agent not in ("lf", "ad"):
        return f"agent={cfg.agent} has no context"
    if cfg.context != "stored":
        return f"context={cfg.context} stores no context"
    if not (cfg.forward_connections or cfg.recurrent):
        return "its cells read no context (forward_connections=false recurrent=false)"
    return None


def _load(out: Path):
    """(config, trainer, real runs' params, buffer data as numpy, vector steps written)."""
    if not (out / "config.json").is_file():
        raise StalenessError(f"{out}: no config.json there (not an lfjax run directory)")
    cfg = make_config(json.loads((out / "config.json").read_text()))
    why = why_not_measurable(cfg)
    if why:
        raise StalenessError(f"{out}: {why}; staleness needs a context=stored replay run of lf or ad")
    path = out / "checkpoint" / "state.msgpack"
    if not path.is_file():
        raise StalenessError(f"{out}: no checkpoint/state.msgpack (a finished run keeps only its params)")
    trainer = make_trainer(cfg)
    raw = serialization.msgpack_restore(path.read_bytes())["state"]
    n = run_grid(cfg).num_runs  # rows past n are the layout's padding
    params = serialization.from_state_dict(params_template(trainer, n), jax.tree.map(lambda x: x[:n], raw["params"]))
    data = {k: np.asarray(raw["buffer_state"]["data"][k][:n]) for k in ("obs", "is_first", "context")}
    if data["is_first"].shape[2:] != (cfg.num_envs,):  # [runs, T, E] on one device per run
        raise StalenessError(f"{out}: its replay is laid out {data['is_first'].shape}, not [runs, T, {cfg.num_envs}]")
    written = np.asarray(raw["env_steps"][:n]) // cfg.num_envs
    return cfg, trainer, params, data, written


def draw_windows(rng: np.random.Generator, capacity: int, written: int, num_envs: int, count: int, steps: int):
    """``count`` windows of ``steps + 1`` vector steps of one env each, their ends uniform
    over the replay's steps that have ``steps`` written before them: ``(ends [B] as
    vector-step indices, envs [B], slots [B, steps + 1])``."""
    size = min(written, capacity)
    if size <= steps:
        raise StalenessError(f"the replay holds {size} steps per env; a window needs more than {steps}")
    ends = rng.integers(written - size + steps, written, size=count)
    envs = rng.integers(0, num_envs, size=count)
    slots = (ends[:, None] - steps + np.arange(steps + 1)[None, :]) % capacity
    return ends, envs, slots


def windows(out: Path, count: int = WINDOWS, reference: int = REFERENCE_STEPS):
    """Per real run: its windows' :class:`Drift` (leaves ``[B, ...]``) and their ages in
    vector steps before the newest written; and the reference's steps: ``reference``, or
    half the replay's steps per env where that is fewer (a short run)."""
    return _windows(out, *_load(out), count, reference)


def _windows(out: Path, cfg, trainer, params, data, written, count: int, reference: int):
    capacity = data["obs"].shape[1]
    # a window's end needs `reference` steps before it in the replay: its oldest `reference`
    # steps are never an end (1.6% of the cpu preset's 6,250 per env); a short run's
    # replay gets a shorter reference, so that windows still end over half of it
    reference = min(reference, min(min(int(w), capacity) for w in written) // 2)
    if not 0 < cfg.context_len < reference:
        raise StalenessError(
            f"{out}: a reference of {reference} steps (the one asked, or half the replay's steps per env) "
            f"does not exceed the run's context_len={cfg.context_len}"
        )
    spec = net_spec(cfg, trainer.env.obs_dim, trainer.env.num_actions)
    act_w = jnp.asarray(trainer.heads[0], jnp.float32)
    fn = jax.jit(lambda p, x, f, h: batch_drift(p, spec, act_w, x, f, h, cfg.context_len))
    drifts, ages = [], []
    for r in range(len(written)):
        rng = np.random.default_rng([SAMPLE_SEED, r])
        ends, envs, slots = draw_windows(rng, capacity, int(written[r]), cfg.num_envs, count, reference)
        p_r = jax.tree.map(lambda x, r=r: x[r], params)
        obs, first, ctx = data["obs"][r], data["is_first"][r], data["context"][r]
        parts = []
        for i in range(0, count, _CHUNK):
            s, e = slots[i : i + _CHUNK], envs[i : i + _CHUNK]
            parts.append(fn(p_r, obs[s, e[:, None]], first[s, e[:, None]], ctx[s[:, -1], e]))
        drifts.append(jax.tree.map(lambda *xs: np.concatenate([np.asarray(x) for x in xs]), *parts))
        ages.append(int(written[r]) - 1 - ends)
    return drifts, ages, reference


# a relative distance is heavy-tailed (a reference near zero makes any gap large), so
# these are medians over the windows; the Q gaps and agreements are means
MEDIANS = ("stored", "burn_in", "half")


def _means(d: Drift, keep: np.ndarray) -> dict:
    return {
        k: (np.median if k in MEDIANS else np.mean)(np.asarray(v)[keep], axis=0).tolist()
        for k, v in d._asdict().items()
    }


def summarise(cfg, drifts: list[Drift], ages: list[np.ndarray], labels: list[dict], reference: int) -> dict:
    """The JSON of :func:`measure`: per run the windows' means (the distances' medians,
    ``MEDIANS``), and the same by quarter of age, newest first."""
    per_step = run_shape(cfg).updates_per_env_step * cfg.num_envs  # the replay's ages count vectorised steps
    runs = []
    for d, age, label in zip(drifts, ages, labels, strict=True):
        edges = np.quantile(age, np.linspace(0, 1, AGE_BINS + 1))
        bins = np.clip(np.searchsorted(edges, age, side="right") - 1, 0, AGE_BINS - 1)
        runs.append(
            dict(
                label,
                age_updates=float(age.mean() * per_step),
                **_means(d, np.ones(len(age), bool)),
                by_age=[
                    dict(age_updates=float(age[bins == b].mean() * per_step), windows=int((bins == b).sum()))
                    | _means(d, bins == b)
                    for b in range(AGE_BINS)
                    if (bins == b).any()
                ],
            )
        )
    return dict(
        reference_steps=reference,
        burn_in_steps=cfg.context_len,
        windows=int(len(ages[0])),
        medians=list(MEDIANS),
        label_keys=sorted({k for label in labels for k in label}),
        runs=runs,
    )


def measure(out: Path, count: int = WINDOWS, reference: int = REFERENCE_STEPS) -> dict:
    """Measure ``out``'s stored contexts and write ``out/staleness.json``."""
    out = Path(out)
    loaded = _load(out)
    cfg = loaded[0]
    drifts, ages, reference = _windows(out, *loaded, count, reference)
    result = summarise(cfg, drifts, ages, run_grid(cfg).labels[: len(drifts)], reference)
    atomic_write_text(out / "staleness.json", json.dumps(result, indent=2))
    return result


def main(argv: list[str]) -> int:
    if not argv or "=" in argv[0]:
        print(__doc__.strip().splitlines()[0], file=sys.stderr)
        return 2
    opts = dict(windows=WINDOWS, reference=REFERENCE_STEPS)
    for a in argv[1:]:
        k, _, v = a.partition("=")
        if k not in opts or not v.isdigit() or int(v) < 1:
            print(f"staleness: {a!r}: accepted windows=N, reference=N (positive integers)", file=sys.stderr)
            return 2
        opts[k] = int(v)
    try:
        result = measure(Path(argv[0]), opts["windows"], opts["reference"])
    except ConfigError as e:
        print(f"staleness: {e}", file=sys.stderr)
        return 2
    for run in result["runs"]:
        label = ", ".join(f"{k}={v}" for k, v in run.items() if k in result["label_keys"])
        print(
            f"{label}: stored {np.mean(run['stored']):.3f}, burn-in {np.mean(run['burn_in']):.3f} "
            f"(relative distance from the reference, mean over cells); greedy action as the reference's "
            f"{run['agree_stored']:.1%} / {run['agree_burn_in']:.1%}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
