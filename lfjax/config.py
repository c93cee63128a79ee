"""Typed, frozen run configuration: defaults, presets, ``key=value`` parsing.

Every setting lives in :class:`Config`. Presets are overrides on top of the
dataclass defaults, applied in this order::

    dataclass defaults -> agent defaults -> preset(agent) -> user overrides

so that a user override always wins and ``resolved_config.json`` says exactly
what ran. The CLI calls :func:`parse_overrides` once; everything after works
with a validated :class:`Config`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from dataclasses import dataclass, field

from lfjax.env_names import env_family, is_gymnasium, resolve_env_name
from lfjax.errors import ConfigError

DATA_AXIS = "data"  # the mesh axis a run's data shards lie on (Config.data_shards)
AUTO = "auto"  # data_shards=auto: the command line's default, resolved before the Config

AGENTS = ("lf", "ad", "dqn", "dqn_minatar")
PRESETS = ("cpu", "paper")
CHOICES = {
    "agent": AGENTS,
    "preset": PRESETS,
    "attention": ("lf", "ad"),
    "act_on": ("top", "mean", "bottom"),
    "loss": ("mse", "huber"),
    "optimizer": ("adam", "rmsprop", "radam"),
    "context": ("stored", "burn_in"),
    "context_init": ("fan_in", "zero", "block"),
    "layer_update": ("vmap", "loop", "fused"),
    "learner": ("replay", "pqn"),
    "lr_decay": ("none", "linear"),
    "matmul_dtype": ("float32", "bfloat16"),  # lfjax.kernels.dense.OPERAND_DTYPES
}


__all__ = ["Config", "ConfigError", "make_config", "parse_overrides", "run_shape", "preset_overrides"]


@dataclass(frozen=True)
class Config:
    # ---- what to run ------------------------------------------------------
    env: str = "breakout"
    agent: str = "lf"
    preset: str = "cpu"
    total_steps: int = 1_000_000  # env steps, summed over the vectorised envs
    num_seeds: int = 1  # vmapped in one jit
    seed: int = 0
    out: str = ""  # empty: runs/<env>-<agent>-<time>/
    overwrite: bool = False
    # ---- environment protocol (DESIGN 2) -----------------------------------
    sticky_prob: float = 0.1  # MinAtar's sticky actions; 0 = gymnax default
    # 0: the protocol's own cap (none for MinAtar, except Freeway's 2500-step
    # game clock; gym's limits for classic control). >0: cap at that many.
    max_episode_steps: int = 0
    num_envs: int = 16
    # ---- network -----------------------------------------------------------
    layers: tuple[int, ...] = (400, 200, 200)  # LF/AD cell widths, bottom first
    forward_connections: bool = True  # cell l reads h_{t-1}^{l+1}
    input_skip: bool = False  # AD: every cell above the first also reads x_t
    recurrent: bool = False  # AD: cell l reads its own h_{t-1}^l
    layer_norm: bool = False  # h = LayerNorm(relu(W u + b)): AD turns it on; also the MLP DQN's hidden layers
    attention: str = "lf"  # lf: tanh(W_q h); ad: 8-head weights from u
    num_heads: int = 8
    scaled_q: bool = False  # Q = <w, h> / sqrt(W) (lfjax.kernels.cells.CellSpec.scaled_q)
    q_scale: bool = False  # Q = exp(s) <w, h>, s learned per cell (lfjax.kernels.cells.CellSpec.q_scale)
    act_on: str = "top"  # which Q acts: the top cell's, the mean of cells, or the bottom cell's
    # vmap: all cells' local gradients in one vmap over the (padded) layer axis;
    # loop: cell by cell at each cell's own widths; fused: loop, with the
    # gradient taken from the forward that gives the targets' context, and the
    # optimiser state per cell at its own shapes (all three: same numbers)
    layer_update: str = "vmap"
    dqn_layers: tuple[int, ...] = ()  # empty: widths matched to the LF net
    # the operands of every network's matrix products (lfjax.kernels.dense): bfloat16
    # rounds both to bfloat16 and sums in float32; parameters, activations and the
    # optimiser stay float32. Changes the numbers (to bfloat16 rounding, not float's)
    matmul_dtype: str = "float32"
    # ---- learning ----------------------------------------------------------
    optimizer: str = "adam"
    lr: float = 1e-4
    adam_b1: float = 0.9
    adam_b2: float = 0.999
    adam_eps: float = 1e-8
    rms_decay: float = 0.95
    rms_eps: float = 0.01
    rms_centered: bool = True
    max_grad_norm: float = 0.0  # 0: no clipping (per cell for LF/AD)
    loss: str = "mse"
    double_q: bool = False
    gamma: float = 0.99
    batch_size: int = 32
    buffer_size: int = 100_000  # transitions, over all envs
    learning_starts: int = 5_000  # env steps before the first update
    train_every: int = 1  # env steps per gradient update
    target_update_every: int = 1_000  # env steps between hard target copies
    eps_start: float = 1.0
    eps_end: float = 0.01
    eps_fraction: float = 0.1  # of total_steps, linear decay
    context: str = "stored"  # how a sampled transition gets h_{t-1}
    context_len: int = 10  # burn-in steps when context=burn_in
    # the initial scale of the weights that read the context (h_{t-1}^{l+1}, h_{t-1}^l):
    # fan_in: one LeCun draw over the whole concatenated input, as the reference's Dense;
    # zero: those rows start at zero and the rest are drawn over the rest's fan-in, so the
    # fresh net is the context-free net and learns to read the past only if it pays;
    # block: every input block (below, x, each context) gets an equal share of the variance
    context_init: str = "fan_in"
    # ---- learner (lfjax.learners.pqn) -------------------------------------
    # replay: the replay buffer and target network above; pqn: no replay, no target
    # network: num_envs envs step rollout_steps steps, every cell's Q(lambda) targets
    # from its own Q-values, then num_epochs x num_minibatches updates (PQN)
    learner: str = "replay"
    rollout_steps: int = 32  # pqn: T, vectorised env steps per rollout
    num_epochs: int = 2  # pqn: K passes over each rollout
    num_minibatches: int = 32  # pqn: M minibatches per pass (of rollout_steps*num_envs/M samples)
    td_lambda: float = 0.65  # pqn: lambda of the Q(lambda) targets (0: one-step Q-learning)
    lr_decay: str = "none"  # linear: lr decays linearly to 0 over the run's updates
    # the learner's rewards are r * reward_scale (the TD targets, so Q's scale); every
    # return reported (metrics, evaluations, summary) is the env's own
    reward_scale: float = 1.0
    # ---- evaluation, logging, outputs -------------------------------------
    eval_episodes: int = 64
    eval_epsilon: float = 0.05
    eval_max_steps: int = 20_000  # per-episode safety cap during evaluation
    eval_per_cell: bool = True  # also evaluate each cell alone and means of cells 1..i
    # env steps between evaluations along the run (out/evals.csv; every head, as the final
    # one); 0: only the final evaluation. Training's numbers do not depend on it.
    eval_every: int = 0
    log_interval: int = 0  # env steps per metrics row; 0: total_steps/100
    progress: bool = True
    tensorboard: bool = False  # also every metrics row as scalars in out/tb/ (lfjax.io.tb; extra [tensorboard])
    checkpoint_every: int = 0  # env steps; 0: only the final checkpoint
    resume: str = ""
    # ---- sweeps and devices (lfjax.hyper, lfjax.drivers.sharding) ---------
    # ((name, (v1, v2, ...)), ...): the grid of traced settings; CLI: sweep.lr=[1e-4,3e-4]
    sweep: tuple[tuple[str, tuple[float, ...]], ...] = ()
    devices: int = 0  # devices the runs are sharded over: 0 = all visible (all hosts' under jax.distributed)
    # Data parallelism inside each run: its envs, replay and every update's batch split
    # over this many devices, the gradients averaged across them (lax.pmean), so the
    # parameters stay one set. A run on N shards is a run of the same distribution as on
    # one, not the same numbers. The CLI splits the CPU into as many XLA devices; its
    # own default is data_shards=auto (lfjax.drivers.sharding.resolve_data_shards).
    data_shards: int = 1

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)


# ---------------------------------------------------------------------------
# Agent defaults and presets
# ---------------------------------------------------------------------------

AGENT_DEFAULTS: dict[str, dict] = {
    "lf": dict(attention="lf", act_on="top"),
    # DESIGN 1.2: the published cell, every change on.
    "ad": dict(
        attention="ad",
        input_skip=True,
        recurrent=True,
        layer_norm=True,
        act_on="mean",
        double_q=True,
        max_grad_norm=1.0,
        adam_b2=0.99,
    ),
    "dqn": dict(act_on="top"),
    "dqn_minatar": dict(
        optimizer="rmsprop",
        lr=2.5e-4,
        batch_size=32,
        buffer_size=100_000,
        target_update_every=1_000,
        train_every=1,
        learning_starts=5_000,
        eps_end=0.1,
        num_envs=1,
        loss="huber",  # smooth L1, as in the MinAtar paper's code
    ),
}

# The cpu preset: what trains in minutes on a 2-core machine (README has the
# measured return and time). Vectorised envs make acting cheap; one update of
# a large batch every few env steps keeps the replay ratio near DQN's.
_CPU_LF = dict(
    total_steps=700_000,
    num_envs=16,
    layers=(128, 64, 64),
    lr=3e-4,
    batch_size=128,
    train_every=4,
    buffer_size=200_000,
    learning_starts=20_000,
    target_update_every=4_000,
    double_q=True,
    # Epsilon over half the run: at the experiments' 1M steps, env steps 20k-520k, the
    # schedule the paper's 5M-step curves (10% of the run) had when read at 1M, so a
    # return at 1M is compared with a curve that explored as long. Measured at 1M, 3
    # seeds on Breakout (lf 21.6 against 22.9 at 0.1: within seed noise), 2 on Asterix
    # (ad 4.70 against 3.48); `python -m experiments.sweeps eps500k`, FINDINGS s.1.
    eps_fraction=0.5,
    # Act on the mean of the cells' Q-values (AD's average_predictions): on
    # Breakout the top cell alone evaluated at 8.8-12.8 after this budget while
    # the mean of the cells of the same network gave 16.4-16.7 (two runs with
    # act_on=top, see README); the cells still learn only from their own losses.
    act_on="mean",
    # Cell by cell at each cell's own widths, each gradient from the forward that
    # gives the targets' context: on this CPU the fastest of the three (LF update
    # in a scan, [128, 64, 64], batch 128: vmap 6.9, loop 4.8, fused 4.5 ms;
    # python -m benchmarks.components --layers 128,64,64 --batch 128); same numbers.
    layer_update="fused",
)

PRESET_OVERRIDES: dict[tuple[str, str], dict] = {
    # LayerNorm in every LF cell: without it the forward-in-time loop (cell l reads
    # h_{t-1}^{l+1}, whose input holds h_t^l) compounds relu activations over an
    # episode until every cell's loss goes to NaN (CartPole at 38-86k steps, Asterix
    # at 630k); with forward connections off, or LayerNorm on, it never did
    # (experiments/FINDINGS.md section 2, `python -m experiments.sweeps stability`).
    # A departure from the seed's cell: AD's normalisation. preset=paper keeps the seed's.
    # And Q = <w, h>/sqrt(W) (scaled_q): with LayerNorm a fresh cell's Q spreads across
    # actions by ~0.5 sqrt(W), which the target's max turns into an overestimate that the
    # bootstrap compounds (Asterix at the reference's replay ratio: cell 0's mean Q 233 by
    # 100k unscaled, 4.3 at 150k scaled). Breakout, this preset, 2 seeds: training return
    # 23.0 against 16.0 unscaled, greedy 28.9 against 21.2 (FINDINGS s.1 and s.5;
    # `python -m experiments.sweeps breakout`). Also a departure from the seed's cell.
    ("lf", "cpu"): dict(_CPU_LF, layer_norm=True, scaled_q=True),
    # AD's attention reads the whole cell input through 8 heads: ~5x the MACs of
    # an LF cell of the same width, so the cpu preset narrows it and trains half as often.
    # Fused, as LF: lone updates ranked loop ahead (at [128, 96, 96], batch 32), but the
    # preset's own training ran 1.05x faster fused on both learners, every round
    # (python -m benchmarks.layer_update --agent ad [--learner pqn]; benchmarks/NOTES.md).
    ("ad", "cpu"): dict(_CPU_LF, layers=(64, 48, 48), train_every=8, layer_update="fused"),
    ("dqn", "cpu"): _CPU_LF,
    ("dqn_minatar", "cpu"): dict(total_steps=1_000_000, eps_fraction=0.1),
    # Paper settings (DESIGN 1.1-1.3). LF: the ICLR network and 5M steps.
    ("lf", "paper"): dict(
        total_steps=5_000_000,
        num_envs=1,
        layers=(400, 200, 200),
        lr=1e-4,
        batch_size=32,
        train_every=4,
        buffer_size=1_000_000,
        learning_starts=50_000,
        target_update_every=1_000,
        context="burn_in",
    ),
    # The AD reference's released training script.
    ("ad", "paper"): dict(
        total_steps=4_000_000,
        num_envs=1,
        layers=(128, 96, 96),
        lr=2.5e-4,
        batch_size=512,
        train_every=2,
        buffer_size=4_000_000,
        learning_starts=50_000,
        target_update_every=1_000,
        eps_end=0.01,
        eps_fraction=0.1,
        context="burn_in",
        context_len=10,
    ),
    ("dqn", "paper"): dict(
        total_steps=5_000_000,
        num_envs=1,
        layers=(400, 200, 200),
        lr=1e-4,
        batch_size=32,
        train_every=4,
        buffer_size=1_000_000,
        learning_starts=50_000,
        target_update_every=1_000,
    ),
    # The MinAtar paper: 5M frames, epsilon over the first 100k frames.
    ("dqn_minatar", "paper"): dict(total_steps=5_000_000, eps_fraction=0.02),
}


# The cpu preset for classic control (CartPole, Acrobot, MountainCar): one set of
# values for the family, the same for every task in it, picked by env and
# overridden by any key given. Where they come from: the AD reference's released
# script (lr 2.5e-4, target copied every 1000 env steps, epsilon to 0.01 over 10%
# of the run after learning starts, double Q); CleanRL's CartPole DQN (batch 128,
# learning starts at 10k, a small replay); 4 envs instead of MinAtar's 16 so that an
# episode of 500 steps is not spread over too few updates; LayerNorm in the LF cell
# (the stability fix, see PRESET_OVERRIDES). The replay ratio (32 samples per env
# step) and the target period were chosen by `python -m experiments.sweeps
# classic-preset` (experiments/SWEEPS.md, FINDINGS.md section 3).
_CLASSIC = dict(
    num_envs=4,
    layers=(128, 64, 64),
    lr=2.5e-4,
    batch_size=128,
    train_every=4,
    buffer_size=50_000,
    learning_starts=10_000,
    target_update_every=1_000,
    eps_end=0.01,
    eps_fraction=0.1,
    double_q=True,
    act_on="mean",  # as on MinAtar (see _CPU_LF)
    layer_update="fused",
)
# No temporal context on classic control: the cells read neither h_{t-1}^{l+1} (forward
# connections) nor their own h_{t-1} (AD's recurrence). A departure from the published
# model (preset=paper keeps it), measured: with a context the cells missed Acrobot and
# MountainCar however it was computed (stored: lf -114.5 on Acrobot; burn-in 10: lf
# -106.6, ad -268.8; burn-in 30: lf -109.8; lf on MountainCar -200, never at the flag)
# and however its weights started (context_init=zero: ad -188 / -130, block: -340 / -194),
# and without one lf met CartPole (459 / 492), Acrobot (-73.8 / -77.5) and MountainCar
# (-105.8 / -106.6), ad Acrobot (-76.4 / -76.0), at about half the update cost (a sample
# is one step: nothing stored, nothing burnt in). The observation there is the whole
# state, so the past has nothing to add that the input lacks (`python -m
# experiments.sweeps classic-context`, 2 seeds, training return; FINDINGS.md s. 3).
_NO_CONTEXT = dict(forward_connections=False, recurrent=False)
_CPU_CLASSIC: dict[str, dict] = {
    # Unscaled Q here: CartPole's values reach ~100, which a scaled cell (|Q| ~ sqrt(W) at
    # unit LayerNorm scale) must grow its scale for; 2 seeds, 200k: training return 202.9
    # scaled against 212.2 unscaled, lower at 50k-150k (`experiments.sweeps classic-preset`).
    "lf": dict(_CLASSIC, **_NO_CONTEXT, layer_norm=True, scaled_q=False),
    # AD keeps its own cell (LayerNorm, input skip, 8-head weights) and, as on MinAtar, narrower cells
    "ad": dict(_CLASSIC, **_NO_CONTEXT, layers=(64, 48, 48), layer_update="loop"),
    "dqn": dict(_CLASSIC),
    "dqn_minatar": {},  # needs an image: refused on classic control
}


# learner=pqn: PQN's published settings (Gallici et al. 2024; purejaxql's
# pqn_minatar.yaml and pqn_cartpole.yaml), applied after the preset, for every agent
# (the cells' widths stay the preset's). MinAtar: 10M steps, 128 envs x 32 steps,
# 2 epochs x 32 minibatches, RAdam lr 5e-4 decayed linearly to 0, gradients clipped
# at norm 10 (per cell for LF/AD), gamma 0.99, lambda 0.65, LayerNorm, epsilon 1 ->
# 0.05 over the first 10% of the run. PQN tests greedily: summary.json's
# greedy_return; final_return keeps eval_epsilon (0.05) to compare with the replay
# learner. Classic control (its CartPole settings, without their reward scale 0.1):
# 500k steps, 32 envs x 64 steps, 4 epochs x 16 minibatches, lr 1e-4, lambda 0.95,
# epsilon 1 -> 0.2 over 20%.
_PQN = dict(
    optimizer="radam",
    max_grad_norm=10.0,
    lr_decay="linear",
    gamma=0.99,
    layer_norm=True,
    eps_start=1.0,
    double_q=False,  # no target network: each cell bootstraps on its own max_a Q^l
    context="stored",  # h_{t-1} is the rollout's (the replay learner's stored context)
)
LEARNER_OVERRIDES: dict[tuple[str, str], dict] = {
    ("pqn", "minatar"): dict(
        _PQN,
        total_steps=10_000_000,
        num_envs=128,
        rollout_steps=32,
        num_epochs=2,
        num_minibatches=32,
        lr=5e-4,
        td_lambda=0.65,
        eps_end=0.05,
        eps_fraction=0.1,
    ),
    ("pqn", "classic"): dict(
        _PQN,
        total_steps=500_000,
        num_envs=32,
        rollout_steps=64,
        num_epochs=4,
        num_minibatches=16,
        lr=1e-4,
        td_lambda=0.95,
        eps_end=0.2,
        eps_fraction=0.2,
    ),
}


def preset_overrides(agent: str, preset: str, family: str) -> dict:
    """The preset's values for this agent and task family (``minatar`` or ``classic``)."""
    base = dict(PRESET_OVERRIDES.get((agent, preset), {}))
    if preset == "cpu" and family == "classic":
        base.update(_CPU_CLASSIC[agent])
    return base


# ---------------------------------------------------------------------------
# Parsing and validation
# ---------------------------------------------------------------------------

_FIELDS = {f.name: f for f in dataclasses.fields(Config)}
# Settings that enter the computation only as numbers (not as shapes, loop lengths or
# branches), so that tracing them is exact: what ``sweep.KEY=...`` accepts (lfjax.hyper)
SWEEPABLE = ("lr", "gamma", "eps_start", "eps_end", "eps_fraction")
_TYPES = typing.get_type_hints(Config)


def _parse_bool(key: str, raw: str) -> bool:
    low = raw.strip().lower()
    if low in ("true", "1", "yes", "on"):
        return True
    if low in ("false", "0", "no", "off"):
        return False
    raise ConfigError(f"{key}={raw!r}: expected a boolean (true or false)")


def _parse_int(key: str, raw: str) -> int:
    text = raw.strip().replace("_", "")
    try:
        return int(text)
    except ValueError:
        pass
    try:
        value = float(text)  # accept 1e6
    except ValueError:
        raise ConfigError(f"{key}={raw!r}: expected an integer") from None
    if not math.isfinite(value) or value != int(value):
        raise ConfigError(f"{key}={raw!r}: expected an integer")
    return int(value)


def _parse_float(key: str, raw: str) -> float:
    try:
        value = float(raw.strip())
    except ValueError:
        raise ConfigError(f"{key}={raw!r}: expected a number") from None
    if not math.isfinite(value):
        raise ConfigError(f"{key}={raw!r}: expected a finite number")
    return value


def _parse_int_tuple(key: str, raw: str) -> tuple[int, ...]:
    text = raw.strip().strip("[]()").strip()
    if not text:
        return ()
    return tuple(_parse_int(key, part) for part in text.split(","))


def _parse_typed(key: str, raw: str, typ):
    if typ is bool:
        return _parse_bool(key, raw)
    if typ is int:
        return _parse_int(key, raw)
    if typ is float:
        return _parse_float(key, raw)
    if typing.get_origin(typ) is tuple:
        return _parse_int_tuple(key, raw)
    if typ is str or (isinstance(typ, types.UnionType)):
        return raw
    raise AssertionError(f"no parser for {key}: {typ}")  # a bug, not user input


def _parse_value(key: str, raw):
    if not isinstance(raw, str) or key == "sweep":  # sweep: see _normalise_sweep
        return raw
    if (key, raw) == ("data_shards", AUTO):
        raise ConfigError("data_shards='auto' is the command line's (python -m lfjax.train); here give a count")
    return _parse_typed(key, raw, _TYPES[key])


def _unknown_key(key: str, accepted=_FIELDS) -> ConfigError:
    import difflib

    close = difflib.get_close_matches(key, accepted, n=1)
    hint = f" (did you mean {close[0]}?)" if close else ""
    return ConfigError(f"unknown key {key!r}{hint}; accepted keys: {', '.join(sorted(accepted))}")


def _split_arg(arg: str, example: str) -> tuple[str, str]:
    if "=" not in arg:
        raise ConfigError(f"argument {arg!r} is not key=value (e.g. {example})")
    key, raw = arg.split("=", 1)
    return key.strip(), raw


def parse_overrides(args: list[str]) -> dict:
    """``["env=breakout", "lr=1e-4"]`` -> ``{"env": "breakout", "lr": 1e-4}``."""
    out: dict = {}
    sweep: list = []
    for arg in args:
        key, raw = _split_arg(arg, "env=breakout total_steps=20000")
        if key.startswith("sweep."):
            sweep.append(_parse_sweep_axis(key[len("sweep.") :], raw))
            continue
        if key not in _FIELDS:
            raise _unknown_key(key)
        # auto: the command line's, resolved at its edge against the host (resolve_data_shards)
        out[key] = AUTO if (key, raw) == ("data_shards", AUTO) else _parse_value(key, raw)
    if sweep:
        out["sweep"] = tuple(sweep)
    return out


HELP_FLAGS = ("-h", "--help", "help")
_DURATION_UNITS = {"s": 1.0, "m": 60.0, "h": 3600.0}


def parse_duration(key: str, text: str) -> float:
    """Seconds from a command line's ``key=`` value: ``90`` or ``90s``, ``45m``, ``2h``; > 0."""
    t = str(text).strip().lower()
    scale = _DURATION_UNITS.get(t[-1:])
    try:
        seconds = float(t[:-1] if scale else t) * (scale or 1.0)
    except ValueError:
        raise ConfigError(f"{key}={text!r}: expected seconds or a duration such as 90s, 45m, 2h") from None
    if not (math.isfinite(seconds) and seconds > 0):
        raise ConfigError(f"{key}={text!r}: must be a duration > 0")
    return seconds


def split_time_limit(args: list[str]) -> tuple[list[str], str | None]:
    """``lfjax.train``'s ``time_limit=`` apart from the run's keys: it bounds this sitting,
    not the run (a resumed run may have another, or none), so it is not part of the config."""
    limits = [a.split("=", 1)[1] for a in args if a.startswith("time_limit=")]
    return [a for a in args if not a.startswith("time_limit=")], (limits[-1] if limits else None)


def wants_help(args: list[str]) -> bool:
    """Whether a command line asks for its usage (``-h``, ``--help`` or ``help`` anywhere)."""
    return any(a in HELP_FLAGS for a in args)


def parse_args(args: list[str], fields: dict[str, type], example: str) -> dict:
    """Another command's ``key=value`` arguments, parsed and reported as :func:`parse_overrides` does.

    ``fields``: the accepted keys and their types (bool, int, float, str,
    tuple[int, ...]); ``example``: shown when an argument is not key=value.
    """
    out: dict = {}
    for arg in args:
        key, raw = _split_arg(arg, example)
        if key not in fields:
            raise _unknown_key(key, fields)
        out[key] = _parse_typed(key, raw, fields[key])
    return out


def _parse_sweep_axis(name: str, raw) -> tuple[str, tuple[float, ...]]:
    if name not in SWEEPABLE:
        raise ConfigError(f"sweep.{name}: cannot be swept; sweepable (traced) keys: {', '.join(SWEEPABLE)}")
    if isinstance(raw, str):
        text = raw.strip().strip("[]()").strip()
        values = tuple(_parse_float(f"sweep.{name}", v) for v in text.split(",") if v.strip())
    else:
        values = tuple(float(v) for v in raw)
    if not values:
        raise ConfigError(f"sweep.{name}={raw!r}: give at least one value, e.g. sweep.{name}=[1e-4,3e-4]")
    return name, values


def _normalise_sweep(sweep) -> tuple:
    """From the CLI tuple or config.json's list of [name, [values]] pairs."""
    if isinstance(sweep, str):
        raise ConfigError("sweep: pass sweep.<key>=[v1,v2] on the command line")
    axes = tuple(_parse_sweep_axis(name, values) for name, values in sweep)
    names = [n for n, _ in axes]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ConfigError(f"sweep.{dup[0]} given twice; give each swept key once")
    return axes


def make_config(overrides: dict | None = None, **kwargs) -> Config:
    """Resolve defaults, agent defaults, preset, then ``overrides``; validate."""
    user = dict(overrides or {}, **kwargs)
    for key in user:
        if key not in _FIELDS:
            raise _unknown_key(key)
    user = {k: _parse_value(k, v) for k, v in user.items()}
    agent = user.get("agent", Config.agent)
    preset = user.get("preset", Config.preset)
    _check_choice("agent", agent)
    _check_choice("preset", preset)
    env = user.get("env", Config.env)
    if not isinstance(env, str):
        raise ConfigError(f"env={env!r}: expected a name, e.g. env=breakout")
    values: dict = {}
    values.update(AGENT_DEFAULTS[agent])
    values.update(preset_overrides(agent, preset, env_family(env)))
    learner = user.get("learner", Config.learner)
    _check_choice("learner", learner)
    values.update(LEARNER_OVERRIDES.get((learner, env_family(env)), {}))
    values.update(user)
    if "learning_starts" not in user:
        # A preset's replay warm-up is sized for its own budget; a short run
        # (total_steps=20000) still trains: at most a quarter of it is warm-up.
        total = values.get("total_steps", Config.total_steps)
        values["learning_starts"] = min(values.get("learning_starts", Config.learning_starts), total // 4)
    values["layers"] = tuple(values.get("layers", Config.layers))
    values["dqn_layers"] = tuple(values.get("dqn_layers", Config.dqn_layers))
    values["sweep"] = _normalise_sweep(values.get("sweep", ()))
    cfg = Config(**values)
    validate(cfg)
    return cfg


def _check_choice(key: str, value, choices: dict = CHOICES) -> None:
    if value not in choices[key]:
        raise ConfigError(f"{key}={value!r} is not accepted; choose one of: {', '.join(choices[key])}")


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ConfigError(msg)


def validate(cfg: Config) -> None:
    """Every check that can be made before tracing; raises :class:`ConfigError`."""
    for key in CHOICES:
        _check_choice(key, getattr(cfg, key))
    resolve_env_name(cfg.env)  # raises ConfigError on unknown env
    for key in (
        "total_steps",
        "num_seeds",
        "rollout_steps",
        "num_epochs",
        "num_minibatches",
        "num_envs",
        "batch_size",
        "buffer_size",
        "train_every",
        "target_update_every",
        "eval_episodes",
        "eval_max_steps",
        "num_heads",
        "context_len",
    ):
        _check(getattr(cfg, key) >= 1, f"{key}={getattr(cfg, key)}: must be >= 1")
    for key in ("learning_starts", "max_episode_steps", "log_interval", "checkpoint_every", "eval_every"):
        _check(getattr(cfg, key) >= 0, f"{key}={getattr(cfg, key)}: must be >= 0")
    _check(0.0 <= cfg.gamma <= 1.0, f"gamma={cfg.gamma}: must be in [0, 1]")
    _check(cfg.lr > 0, f"lr={cfg.lr}: must be > 0")
    _check(cfg.reward_scale > 0, f"reward_scale={cfg.reward_scale}: must be > 0")
    _check(0.0 <= cfg.sticky_prob <= 1.0, f"sticky_prob={cfg.sticky_prob}: must be in [0, 1]")
    for key in ("eps_start", "eps_end", "eval_epsilon"):
        v = getattr(cfg, key)
        _check(0.0 <= v <= 1.0, f"{key}={v}: must be in [0, 1]")
    _check(0.0 <= cfg.eps_fraction <= 1.0, f"eps_fraction={cfg.eps_fraction}: must be in [0, 1]")
    _check(cfg.max_grad_norm >= 0, f"max_grad_norm={cfg.max_grad_norm}: must be >= 0 (0 = off)")
    _check(len(cfg.layers) >= 1, "layers=[]: need at least one cell, e.g. layers=[400,200,200]")
    _check(all(w >= 1 for w in cfg.layers), f"layers={list(cfg.layers)}: widths must be >= 1")
    _check(
        all(w >= 1 for w in cfg.dqn_layers),
        f"dqn_layers={list(cfg.dqn_layers)}: widths must be >= 1 (or empty to match LF)",
    )
    _check(
        cfg.batch_size <= cfg.buffer_size,
        f"batch_size={cfg.batch_size} is larger than buffer_size={cfg.buffer_size}",
    )
    _check(
        cfg.buffer_size >= cfg.num_envs * 2,
        f"buffer_size={cfg.buffer_size}: must hold at least 2 steps of all num_envs={cfg.num_envs} envs",
    )
    k, u = divmod(cfg.train_every, cfg.num_envs), divmod(cfg.num_envs, cfg.train_every)
    _check(
        cfg.learner != "replay" or k[1] == 0 or u[1] == 0,
        f"train_every={cfg.train_every} and num_envs={cfg.num_envs}: one must divide the other",
    )
    _check(0.0 <= cfg.td_lambda <= 1.0, f"td_lambda={cfg.td_lambda}: must be in [0, 1]")
    if cfg.learner == "pqn":
        _check(not cfg.double_q, "double_q=true needs a target network; learner=pqn has none (double_q=false)")
        _check(
            cfg.context == "stored",
            "context=burn_in is the replay's; learner=pqn keeps the rollout's context (context=stored)",
        )
        n = cfg.rollout_steps * cfg.num_envs
        _check(
            n % cfg.num_minibatches == 0,
            f"num_minibatches={cfg.num_minibatches} must divide rollout_steps*num_envs={n} (learner=pqn)",
        )
    _check(cfg.devices >= 0, f"devices={cfg.devices}: must be >= 0 (0 = all visible devices)")
    if cfg.data_shards != 1:
        n = cfg.data_shards
        _check(n >= 1, f"data_shards={n}: must be >= 1 (1 = no data parallelism)")
        _check(
            not is_gymnasium(cfg.env),
            f"data_shards={n}: env={cfg.env} is stepped on the host; data parallelism needs a jax env",
        )
        for name in ("num_envs",) + (("batch_size", "buffer_size") if cfg.learner == "replay" else ()):
            v = getattr(cfg, name)
            _check(v % n == 0, f"data_shards={n} must divide {name}={v} (each shard holds 1/{n} of it)")
        if cfg.learner == "pqn":  # each shard cuts its own rollout into the minibatches' parts
            local = cfg.rollout_steps * cfg.num_envs // n
            _check(
                local % cfg.num_minibatches == 0,
                f"num_minibatches={cfg.num_minibatches} must divide each data shard's rollout_steps*num_envs/"
                f"{n}={local} (learner=pqn, data_shards={n})",
            )
    for name, vals in cfg.sweep:
        for v in vals:  # every grid point must be a valid config of its own
            try:
                validate(dataclasses.replace(cfg, sweep=(), **{name: v}))
            except ConfigError as e:
                raise ConfigError(f"sweep.{name}: {e}") from None
    if cfg.context == "burn_in":
        per_env = cfg.buffer_size // cfg.num_envs
        _check(
            per_env > cfg.context_len + 1,
            f"context_len={cfg.context_len}: the buffer holds only {per_env} steps per env",
        )


@dataclass(frozen=True)
class RunShape:
    """The static loop structure derived from a config (Python ints only)."""

    acts_per_block: int  # vectorised env steps per block
    updates_per_block: int
    block_steps: int  # env steps per block
    blocks_per_chunk: int
    chunk_steps: int
    num_chunks: int
    warmup_chunks: int  # chunks without updates (filling the replay)
    total_steps: int  # what actually runs: num_chunks * chunk_steps
    extra: dict = field(default_factory=dict)

    @property
    def updates_per_env_step(self) -> float:
        """Updates per env step (not per vectorised step): what turns an age in env steps into updates."""
        return self.updates_per_block / self.block_steps


def run_shape(cfg: Config) -> RunShape:
    if cfg.learner == "pqn":
        return _pqn_run_shape(cfg)
    acts = max(1, cfg.train_every // cfg.num_envs)
    updates = max(1, cfg.num_envs // cfg.train_every)
    block_steps = acts * cfg.num_envs
    interval = cfg.log_interval or max(block_steps, cfg.total_steps // 100)
    bpc = max(1, interval // block_steps)
    chunk_steps = bpc * block_steps
    num_chunks = max(1, cfg.total_steps // chunk_steps)
    warmup = -(-cfg.learning_starts // chunk_steps)
    # The first update needs batch_size transitions and, for burn-in, full sequences.
    seq = cfg.context_len + 1 if cfg.context == "burn_in" else 1
    need = max(cfg.batch_size, seq * cfg.num_envs)
    warmup = max(warmup, -(-need // chunk_steps))
    if warmup >= num_chunks:
        raise ConfigError(
            f"total_steps={cfg.total_steps}: must exceed learning_starts="
            f"{cfg.learning_starts} by at least one log interval ({chunk_steps} env steps)"
        )
    return RunShape(
        acts_per_block=acts,
        updates_per_block=updates,
        block_steps=block_steps,
        blocks_per_chunk=bpc,
        chunk_steps=chunk_steps,
        num_chunks=num_chunks,
        warmup_chunks=warmup,
        total_steps=num_chunks * chunk_steps,
    )


def _pqn_run_shape(cfg: Config) -> RunShape:
    """learner=pqn: a block is one rollout (rollout_steps vectorised steps) and its
    num_epochs x num_minibatches updates; no warm-up."""
    block_steps = cfg.rollout_steps * cfg.num_envs
    interval = cfg.log_interval or max(block_steps, cfg.total_steps // 100)
    bpc = max(1, interval // block_steps)
    chunk_steps = bpc * block_steps
    num_chunks = cfg.total_steps // chunk_steps
    if num_chunks < 1:
        raise ConfigError(
            f"total_steps={cfg.total_steps}: learner=pqn needs at least one rollout of "
            f"rollout_steps*num_envs={block_steps} env steps"
        )
    return RunShape(
        acts_per_block=cfg.rollout_steps,
        updates_per_block=cfg.num_epochs * cfg.num_minibatches,
        block_steps=block_steps,
        blocks_per_chunk=bpc,
        chunk_steps=chunk_steps,
        num_chunks=num_chunks,
        warmup_chunks=0,
        total_steps=num_chunks * chunk_steps,
    )
