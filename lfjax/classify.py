"""Supervised Local-Forward: ``python -m lfjax.classify data=digits|mnist|cifar10 ...``.

The RL cells of :mod:`lfjax.kernels.cells`, stacked and trained exactly as in
:mod:`lfjax.agents.lf`, on a classification task instead of a TD target:

- **Scores.** A cell scores the K classes as an LF cell scores actions:
  ``CellSpec(num_actions=K)``, so ``q^l = [<tanh(W_q^{l,c} h^l + b_c), h^l>]_c``
  (or the AD cell's 8-head weights for ``model=ad``).
- **Local losses.** Cell l's loss is a function of its scores only; its
  inputs (the activations of the cell below, of the cell above at the
  previous presentation, and its own) enter through ``stop_gradient``
  (:func:`lfjax.kernels.network.cell_input`), so no error crosses cells. All L
  gradients come from one ``jax.vmap(jax.value_and_grad(cell_loss))`` over
  the padded layer axis (``layer_update=vmap``), or cell by cell at each
  cell's own widths (``loop``; same numbers), and the optimiser is vmapped
  over cells too, so nothing couples them.
- **Which loss.** ``loss=ce`` (default): softmax cross-entropy of the cell's
  class scores. ``loss=mse``: squared error to the one-hot label, summed over
  classes. MSE is what the RL cell's own loss becomes if classification is
  read as a one-step bandit (reward 1 for the right class, gamma 0, every
  class's reward observed): the cell is a regressor of values, and the paper
  gives it no other loss. Cross-entropy is the default because it is the
  loss of supervised classification (the setting of the paper's MNIST and
  CIFAR-10 numbers, for which the thread names no loss), and the backprop
  MLP here uses the same ``loss`` either way, so the comparison stays like
  with like. Measured (``experiments/SUPERVISED.md``): on digits MSE did as
  well or better, for LF and the MLP alike; on MNIST it cost LF 0.8 points
  (97.8% against 98.6%, same net and epochs) while the MLP was level.
- **Prediction.** The mean of the cells' scores, as AD acts on the mean of
  its cells' Q-values; every cell's own accuracy is reported too.

**No time axis.** A single image has no "previous time step", so the
forward-in-time connections (cell l reads h^{l+1} from t-1) have nothing to
read. ``presentations=1`` (default): the image is shown once and the
forward (and AD's recurrent) connections are left out, so each cell reads
only the cell below (and, for AD, the image: the input skip); this is the
paper's "no forward connections" network, and the one Hinton's FF results
say learns well on MNIST without top-down signals. ``presentations=P > 1``:
the same image is shown P times, cell l reads h^{l+1} (and AD its own h^l)
from the previous presentation, zero at the first, as an episode starts
from a zero context; the loss and the prediction are those of the last
presentation, the earlier ones only build the context (constants, as in
RL's stored or burned-in context).

The backprop baseline (``model=backprop``) is an MLP of about the same
number of parameters (:func:`lfjax.agents.dqn.matched_widths`) trained end
to end on the same loss, in the same harness.

Structure (purejaxrl-style): ``make_classifier(cfg, data)`` gives pure
``init(key)``, ``epoch(state, i)`` and ``train(key)``, the whole run one
``lax.scan`` over epochs of a ``lax.scan`` over minibatches; seeds are
``jax.jit(jax.vmap(train))(keys)``. The CLI calls the same ``epoch`` one
epoch at a time (progress, metrics as they come) with the same numbers.
"""

from __future__ import annotations

import csv
import dataclasses
import datetime
import json
import sys
import time
import typing
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax

from lfjax import config
from lfjax.config import (
    ConfigError,
    _check,
    _parse_bool,
    _parse_float,
    _parse_int,
    _parse_int_tuple,
)
from lfjax.hyper import seed_keys
from lfjax.io.data import DATASETS, Dataset, load_dataset
from lfjax.kernels.cells import CellSpec, cell_apply, pad_cell
from lfjax.kernels.network import Context, NetSpec, cells_of, init_network, network_step, out_masks, zero_context

MODELS = ("lf", "ad", "backprop")
CHOICES = {
    "data": DATASETS,
    "model": MODELS,
    "loss": ("ce", "mse"),
    "lr_schedule": ("cosine", "constant"),
    "layer_update": ("vmap", "loop"),
}


@dataclass(frozen=True)
class ClassifyConfig:
    data: str = "digits"
    data_dir: str = ""  # the folder holding mnist's IDX files or cifar10's batches
    model: str = "lf"  # lf: the ICLR cell; ad: the published cell; backprop: a matched MLP
    layers: tuple[int, ...] = (256, 256)  # cell widths, bottom first (the MLP's shape too)
    mlp_layers: tuple[int, ...] = ()  # empty: the MLP's widths matched to the LF/AD net's parameters
    presentations: int = 1  # how many times an image is shown (>1: forward connections, see above)
    num_heads: int = 8  # AD cell
    loss: str = "ce"
    epochs: int = 40
    batch_size: int = 64
    lr: float = 1e-3
    lr_schedule: str = "cosine"  # cosine decay to 0 over the run, or constant
    weight_decay: float = 0.0  # AdamW's decoupled decay
    max_grad_norm: float = 0.0  # 0: no clipping (per cell for LF/AD)
    layer_update: str = "vmap"  # vmap over the padded layer axis, or loop: cell by cell (same numbers)
    eval_batch: int = 1000  # test images per forward when evaluating
    num_seeds: int = 1  # vmapped in one jit
    seed: int = 0
    out: str = ""  # empty: runs/classify-<data>-<model>-<time>/
    overwrite: bool = False
    progress: bool = True
    save_params: bool = True  # params.msgpack (seeds on the leading axis)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# Per data set: what the run defaults to (applied after the dataclass defaults,
# before the user's keys, like lfjax.config's presets).
DATA_DEFAULTS: dict[str, dict] = {
    "digits": dict(layers=(256, 256), epochs=40, batch_size=64, lr=1e-3),
    "mnist": dict(layers=(1024, 512, 512), epochs=30, batch_size=128, lr=1e-3),
    "cifar10": dict(layers=(1024, 512, 512), epochs=40, batch_size=128, lr=3e-4),
}

_FIELDS = {f.name: f for f in dataclasses.fields(ClassifyConfig)}
_TYPES = typing.get_type_hints(ClassifyConfig)


def _parse_value(key: str, raw):
    if not isinstance(raw, str):
        return raw
    typ = _TYPES[key]
    if typ is bool:
        return _parse_bool(key, raw)
    if typ is int:
        return _parse_int(key, raw)
    if typ is float:
        return _parse_float(key, raw)
    if typing.get_origin(typ) is tuple:
        return _parse_int_tuple(key, raw)
    return raw


def _unknown_key(key: str) -> ConfigError:
    import difflib

    close = difflib.get_close_matches(key, _FIELDS, n=1)
    hint = f" (did you mean {close[0]}?)" if close else ""
    return ConfigError(f"unknown key {key!r}{hint}; accepted keys: {', '.join(sorted(_FIELDS))}")


def parse_overrides(args: list[str]) -> dict:
    out = {}
    for arg in args:
        if "=" not in arg:
            raise ConfigError(f"argument {arg!r} is not key=value (e.g. data=digits model=lf)")
        key, raw = (s.strip() for s in arg.split("=", 1))
        if key not in _FIELDS:
            raise _unknown_key(key)
        out[key] = _parse_value(key, raw)
    return out


def make_classify_config(overrides: dict | None = None, **kwargs) -> ClassifyConfig:
    """Dataclass defaults, then the data set's defaults, then ``overrides``; validated."""
    user = dict(overrides or {}, **kwargs)
    for key in user:
        if key not in _FIELDS:
            raise _unknown_key(key)
    user = {k: _parse_value(k, v) for k, v in user.items()}
    data = user.get("data", ClassifyConfig.data)
    _check_choice("data", data)
    values = dict(DATA_DEFAULTS[data], **user)
    for key in ("layers", "mlp_layers"):
        if key in values:
            values[key] = tuple(values[key])
    cfg = ClassifyConfig(**values)
    validate(cfg)
    return cfg


def _check_choice(key: str, value) -> None:
    config._check_choice(key, value, CHOICES)


def validate(cfg: ClassifyConfig) -> None:
    for key in CHOICES:
        _check_choice(key, getattr(cfg, key))
    for key in ("epochs", "batch_size", "num_seeds", "presentations", "num_heads", "eval_batch"):
        _check(getattr(cfg, key) >= 1, f"{key}={getattr(cfg, key)}: must be >= 1")
    _check(cfg.lr > 0, f"lr={cfg.lr}: must be > 0")
    _check(cfg.weight_decay >= 0, f"weight_decay={cfg.weight_decay}: must be >= 0")
    _check(cfg.max_grad_norm >= 0, f"max_grad_norm={cfg.max_grad_norm}: must be >= 0 (0 = off)")
    _check(len(cfg.layers) >= 1, "layers=[]: need at least one cell, e.g. layers=[256,256]")
    _check(all(w >= 1 for w in cfg.layers), f"layers={list(cfg.layers)}: widths must be >= 1")
    _check(all(w >= 1 for w in cfg.mlp_layers), f"mlp_layers={list(cfg.mlp_layers)}: widths must be >= 1")
    _check(
        cfg.data == "digits" or bool(cfg.data_dir),
        f"data={cfg.data}: give data_dir=DIR, the folder holding its files (nothing is downloaded)",
    )


# ---------------------------------------------------------------------------
# The models: a record of pure functions, so the harness treats all alike
# ---------------------------------------------------------------------------


class Model(NamedTuple):
    """``scores(params, x [B, D]) -> [B, C, K]`` (C cells, or 1 for the MLP);
    ``step(params, opt_state, x [B, D], y [B]) -> (params, opt_state, loss [C], acc [C])``."""

    name: str
    num_cells: int
    num_params: int
    init: Any
    init_opt: Any
    step: Any
    scores: Any


def net_spec(cfg: ClassifyConfig, obs_dim: int, num_classes: int) -> NetSpec:
    ad = cfg.model == "ad"
    many = cfg.presentations > 1  # a single presentation has no previous one to read
    return NetSpec(
        widths=tuple(cfg.layers),
        obs_dim=obs_dim,
        cell=CellSpec(num_actions=num_classes, attention="ad" if ad else "lf", layer_norm=ad, num_heads=cfg.num_heads),
        forward=many,
        input_skip=ad,
        recurrent=ad and many,
    )


def score_loss(q: jax.Array, y: jax.Array, kind: str) -> jax.Array:
    """Mean over the batch of one head's loss: ``q [B, K]`` scores, ``y [B]`` labels."""
    chex.assert_rank(q, 2)
    chex.assert_shape(y, (q.shape[0],))
    if kind == "ce":
        return jnp.mean(optax.softmax_cross_entropy_with_integer_labels(q, y))
    onehot = jax.nn.one_hot(y, q.shape[-1], dtype=q.dtype)
    return jnp.mean(jnp.sum(jnp.square(q - onehot), axis=-1))


def _accuracy(q: jax.Array, y: jax.Array) -> jax.Array:
    return jnp.mean((jnp.argmax(q, axis=-1) == y).astype(jnp.float32))


def present(params, spec: NetSpec, x: jax.Array, presentations: int):
    """Show one image ``x [D]`` ``presentations`` times; the last presentation's
    :class:`~lfjax.kernels.network.StepOut` (h, q ``[L, K]``, every cell's input u)."""
    ctx = zero_context(spec)
    for _ in range(presentations - 1):
        # the context is a constant, as a stored or burned-in context in RL
        ctx = Context(h=jax.lax.stop_gradient(network_step(params, spec, ctx, x).h))
    return network_step(params, spec, ctx, x)


def cell_loss(p_l, u_l, y, mask_l, cell: CellSpec, loss_kind: str):
    """Cell l's local loss from its own input ``u_l [B, D_in]`` (constants); aux: its accuracy."""
    q = jax.vmap(lambda u: cell_apply(p_l, u, cell, mask_l)[1])(u_l)
    return score_loss(q, y, loss_kind), _accuracy(q, y)


def local_grads(params, spec: NetSpec, u, y, loss_kind: str):
    """All L local gradients in one vmap over the layer axis: ``u [B, L, D_in_max]``, ``y [B]``."""
    fn = jax.value_and_grad(partial(cell_loss, cell=spec.cell, loss_kind=loss_kind), has_aux=True)
    (loss, acc), grads = jax.vmap(fn, in_axes=(0, 1, None, 0))(params, u, y, jnp.asarray(out_masks(spec)))
    return grads, loss, acc


def local_grads_looped(params, spec: NetSpec, u, y, loss_kind: str):
    """The same, one cell at a time at the cell's own widths (no padding in the matmuls);
    what the vmapped update is tested against, and ``layer_update=loop``."""
    fn = jax.value_and_grad(partial(cell_loss, cell=spec.cell, loss_kind=loss_kind, mask_l=None), has_aux=True)
    outs = []
    for l, p_l in enumerate(cells_of(params, spec)):
        (loss, acc), g = fn(p_l, u[:, l, : spec.input_dim(l)], y)
        outs.append((loss, acc, pad_cell(g, spec.d_in_max, spec.w_max)))
    grads = jax.tree.map(lambda *g: jnp.stack(g), *[g for _, _, g in outs])
    return grads, jnp.stack([o[0] for o in outs]), jnp.stack([o[1] for o in outs])


def network_losses(params, spec: NetSpec, x, y, loss_kind: str, presentations: int = 1):
    """Every cell's loss ``[L]`` straight through the network (no local
    shortcut): its Jacobian w.r.t. ``params`` must be block diagonal, its
    diagonal blocks equal to :func:`local_grads` (the tests)."""
    q = jax.vmap(present, in_axes=(None, None, 0, None))(params, spec, x, presentations).q  # [B, L, K]
    return jax.vmap(score_loss, in_axes=(1, None, None))(q, y, loss_kind)


def make_optimizer(cfg: ClassifyConfig, total_updates: int) -> optax.GradientTransformation:
    lr = (
        optax.cosine_decay_schedule(cfg.lr, max(1, total_updates))
        if cfg.lr_schedule == "cosine"
        else optax.constant_schedule(cfg.lr)
    )
    chain = [optax.clip_by_global_norm(cfg.max_grad_norm)] if cfg.max_grad_norm > 0 else []
    chain.append(optax.adamw(lr, weight_decay=cfg.weight_decay))
    return optax.chain(*chain)


def make_cell_model(cfg: ClassifyConfig, obs_dim: int, num_classes: int, total_updates: int) -> Model:
    from lfjax.agents.lf import num_params

    spec = net_spec(cfg, obs_dim, num_classes)
    opt = make_optimizer(cfg, total_updates)
    grads_fn = local_grads if cfg.layer_update == "vmap" else local_grads_looped
    forward = jax.vmap(present, in_axes=(None, None, 0, None))

    def step(params, opt_state, x, y):
        u = jax.lax.stop_gradient(forward(params, spec, x, cfg.presentations).u)  # [B, L, D_in_max]
        grads, loss, acc = grads_fn(params, spec, u, y, cfg.loss)
        # per cell: Adam's moments and global-norm clipping see one cell's gradient only
        updates, opt_state = jax.vmap(opt.update)(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss, acc

    return Model(
        name=cfg.model,
        num_cells=spec.num_cells,
        num_params=num_params(spec),
        init=lambda key: init_network(key, spec),
        init_opt=jax.vmap(opt.init),
        step=step,
        scores=lambda params, x: forward(params, spec, x, cfg.presentations).q,
    )


def mlp_widths(cfg: ClassifyConfig, obs_dim: int, num_classes: int) -> tuple[tuple[int, ...], int]:
    """The MLP's widths and the LF/AD net's parameter count they are matched to."""
    from lfjax.agents.dqn import matched_widths
    from lfjax.agents.lf import num_params

    lf_model = "ad" if cfg.model == "ad" else "lf"
    target = num_params(net_spec(dataclasses.replace(cfg, model=lf_model), obs_dim, num_classes))
    if cfg.mlp_layers:
        return tuple(cfg.mlp_layers), target
    return matched_widths(target, obs_dim, num_classes, cfg.layers), target


def make_mlp_model(cfg: ClassifyConfig, obs_dim: int, num_classes: int, total_updates: int) -> Model:
    from lfjax.agents.dqn import MLP, mlp_num_params

    widths, _ = mlp_widths(cfg, obs_dim, num_classes)
    net = MLP(widths=widths, num_actions=num_classes)
    opt = make_optimizer(cfg, total_updates)

    def loss_fn(params, x, y):
        q = net.apply(params, x)
        return score_loss(q, y, cfg.loss), _accuracy(q, y)

    def step(params, opt_state, x, y):
        (loss, acc), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, x, y)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss[None], acc[None]

    return Model(
        name="backprop",
        num_cells=1,
        num_params=mlp_num_params(obs_dim, widths, num_classes),
        init=lambda key: net.init(key, jnp.zeros((1, obs_dim), jnp.float32)),
        init_opt=opt.init,
        step=step,
        scores=lambda params, x: net.apply(params, x)[:, None, :],
    )


# ---------------------------------------------------------------------------
# The harness
# ---------------------------------------------------------------------------


class ClassifyState(NamedTuple):
    params: Any
    opt_state: Any
    key: jax.Array


class EpochMetrics(NamedTuple):
    train_loss: jax.Array  # [C] per cell, mean over the epoch's minibatches
    train_acc: jax.Array  # [C] per cell, on the minibatches as they were trained
    test_acc_cell: jax.Array  # [C] each cell alone on the test set
    test_acc: jax.Array  # [] the prediction: the mean of the cells' scores


class Classifier(NamedTuple):
    cfg: ClassifyConfig
    model: Model
    init: Any  # key -> ClassifyState
    epoch: Any  # (ClassifyState, epoch index) -> (ClassifyState, EpochMetrics)
    evaluate: Any  # params -> (test_acc_cell [C], test_acc [])
    train: Any  # key -> (ClassifyState, EpochMetrics [E])
    steps_per_epoch: int
    mlp_matched_to: int | None  # the LF/AD parameter count the backprop MLP is matched to


def make_classifier(cfg: ClassifyConfig, data: Dataset) -> Classifier:
    n_train, obs_dim = data.x_train.shape
    chex.assert_shape(data.y_train, (n_train,))
    chex.assert_shape(data.x_test, (None, obs_dim))
    k = data.num_classes
    batch = min(cfg.batch_size, n_train)
    steps = n_train // batch  # the remainder of a shuffled epoch is left out (a new one each epoch)
    total = steps * cfg.epochs
    if cfg.model == "backprop":
        model = make_mlp_model(cfg, obs_dim, k, total)
        matched = mlp_widths(cfg, obs_dim, k)[1]
    else:
        model = make_cell_model(cfg, obs_dim, k, total)
        matched = None

    x_train, y_train = jnp.asarray(data.x_train), jnp.asarray(data.y_train)
    # The test set in equal chunks (padding rows masked), so evaluation's memory is bounded.
    n_test = data.x_test.shape[0]
    eb = min(cfg.eval_batch, n_test)
    chunks = -(-n_test // eb)
    pad = chunks * eb - n_test
    x_test = jnp.asarray(np.pad(data.x_test, ((0, pad), (0, 0)))).reshape(chunks, eb, obs_dim)
    y_test = jnp.asarray(np.pad(data.y_test, (0, pad))).reshape(chunks, eb)
    valid = jnp.asarray(np.arange(chunks * eb) < n_test).reshape(chunks, eb)

    def init(key):
        k_init, k_run = jax.random.split(key)
        params = model.init(k_init)
        return ClassifyState(params=params, opt_state=model.init_opt(params), key=k_run)

    def evaluate(params):
        def chunk(args):
            x, y, m = args
            q = model.scores(params, x)  # [eb, C, K]
            hit_cell = (jnp.argmax(q, -1) == y[:, None]) & m[:, None]
            hit_mean = (jnp.argmax(jnp.mean(q, axis=1), -1) == y) & m
            return jnp.sum(hit_cell, 0), jnp.sum(hit_mean)

        hit_cell, hit_mean = jax.lax.map(chunk, (x_test, y_test, valid))
        return jnp.sum(hit_cell, 0) / n_test, jnp.sum(hit_mean) / n_test

    def epoch(state: ClassifyState, i):
        perm = jax.random.permutation(jax.random.fold_in(state.key, i), n_train)[: steps * batch]

        def body(carry, idx):
            params, opt_state = carry
            params, opt_state, loss, acc = model.step(params, opt_state, x_train[idx], y_train[idx])
            return (params, opt_state), (loss, acc)

        (params, opt_state), (loss, acc) = jax.lax.scan(
            body, (state.params, state.opt_state), perm.reshape(steps, batch)
        )
        test_cell, test_mean = evaluate(params)
        metrics = EpochMetrics(jnp.mean(loss, 0), jnp.mean(acc, 0), test_cell, test_mean)
        return state._replace(params=params, opt_state=opt_state), metrics

    def train(key):
        return jax.lax.scan(epoch, init(key), jnp.arange(cfg.epochs))

    return Classifier(cfg, model, init, epoch, evaluate, train, steps, matched)


# ---------------------------------------------------------------------------
# The command line
# ---------------------------------------------------------------------------

USAGE = """usage: python -m lfjax.classify [key=value ...]

  data=digits|mnist|cifar10   data_dir=DIR (mnist, cifar10)   model=lf|ad|backprop
  layers=[256,256]   presentations=N   loss=ce|mse   epochs=N   batch_size=N   lr=X
  num_seeds=N   seed=N   out=DIR   and every field of lfjax.classify.ClassifyConfig.
"""


def default_out_dir(cfg: ClassifyConfig) -> Path:
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = Path("runs") / f"classify-{cfg.data}-{cfg.model}-{stamp}"
    out, i = base, 1
    while out.exists():
        out = base.with_name(f"{base.name}-{i}")
        i += 1
    return out


def prepare_out_dir(cfg: ClassifyConfig) -> Path:
    out = Path(cfg.out) if cfg.out else default_out_dir(cfg)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"out={str(out)!r} exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not cfg.overwrite:
        raise ConfigError(
            f"out={str(out)!r} already holds files; pass overwrite=true to replace them, or choose another out"
        )
    out.mkdir(parents=True, exist_ok=True)
    return out


class Diverged(RuntimeError):
    pass


def run(cfg: ClassifyConfig, out: Path, data: Dataset | None = None) -> dict:
    """Train ``cfg.num_seeds`` seeds in one ``jit(vmap)``, epoch by epoch; write the outputs."""
    from flax import serialization
    from tqdm import tqdm

    from lfjax.io.store import atomic_write_text

    t_start = time.time()
    data = load_dataset(cfg.data, cfg.data_dir) if data is None else data
    clf = make_classifier(cfg, data)
    model = clf.model
    atomic_write_text(out / "config.json", json.dumps(cfg.to_dict(), indent=2))
    n_train, n_test = data.x_train.shape[0], data.x_test.shape[0]
    print(
        f"lfjax.classify: data={cfg.data} ({n_train} train, {n_test} test, {data.x_train.shape[1]} inputs) "
        f"model={cfg.model} cells={model.num_cells} params={model.num_params}"
        + (f" (LF/AD net matched: {clf.mlp_matched_to})" if clf.mlp_matched_to else "")
        + f" seeds={cfg.num_seeds} epochs={cfg.epochs} out={out}",
        flush=True,
    )
    keys = seed_keys(cfg.seed, cfg.num_seeds)
    state = jax.jit(jax.vmap(clf.init))(keys)
    epoch_fn = jax.jit(jax.vmap(clf.epoch, in_axes=(0, None)), donate_argnums=(0,))

    c = model.num_cells
    cols = ["seed", "epoch"] + [f"{m}_cell{i}" for m in ("train_loss", "train_acc", "test_acc") for i in range(c)]
    cols.append("test_acc")
    bar = tqdm(total=cfg.epochs, unit="epoch", disable=not cfg.progress, file=sys.stderr, dynamic_ncols=True)
    t_train = time.time()
    with open(out / "metrics.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for e in range(cfg.epochs):
            state, m = epoch_fn(state, e)
            m = jax.tree.map(np.asarray, m)
            if not np.isfinite(m.train_loss).all():
                bad = sorted(set(np.nonzero(~np.isfinite(m.train_loss))[0].tolist()))
                raise Diverged(f"diverged in epoch {e + 1}: non-finite loss in seed(s) {[cfg.seed + b for b in bad]}")
            for s in range(cfg.num_seeds):
                row = [s, e + 1] + [float(v) for v in (*m.train_loss[s], *m.train_acc[s], *m.test_acc_cell[s])]
                w.writerow(row + [float(m.test_acc[s])])
            f.flush()
            bar.update(1)
            bar.set_postfix_str(f"test acc {np.mean(m.test_acc):.4f}")
    bar.close()
    train_seconds = time.time() - t_train
    examples = cfg.epochs * clf.steps_per_epoch * min(cfg.batch_size, n_train) * cfg.num_seeds
    if cfg.save_params:
        host_params = jax.tree.map(np.asarray, state.params)
        (out / "params.msgpack").write_bytes(serialization.to_bytes(host_params))
    summary = dict(
        data=cfg.data,
        model=cfg.model,
        layers=list(cfg.layers),
        loss=cfg.loss,
        presentations=cfg.presentations,
        epochs=cfg.epochs,
        num_seeds=cfg.num_seeds,
        seed=cfg.seed,
        num_train=n_train,
        num_test=n_test,
        # the prediction (mean of the cells' scores) after the last epoch, per seed
        test_accuracy=[float(x) for x in m.test_acc],
        test_accuracy_mean=float(np.mean(m.test_acc)),
        test_accuracy_per_cell=[[float(x) for x in row] for row in m.test_acc_cell],
        train_accuracy_per_cell=[[float(x) for x in row] for row in m.train_acc],
        num_params=model.num_params,
        num_params_lf_matched=clf.mlp_matched_to,
        # training examples of all seeds per second, compile included
        examples_per_second=examples / train_seconds,
        train_seconds=train_seconds,
        wall_seconds=time.time() - t_start,
        jax_version=jax.__version__,
        device=str(jax.devices()[0]),
    )
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
    cells = np.mean(m.test_acc_cell, 0)
    print(
        f"lfjax.classify: test accuracy per seed {[round(x, 4) for x in summary['test_accuracy']]} "
        f"(mean {summary['test_accuracy_mean']:.4f}; per cell {[round(float(x), 4) for x in cells]}); "
        f"{summary['wall_seconds']:.1f}s; outputs in {out}",
        flush=True,
    )
    return summary


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if any(a in ("-h", "--help", "help") for a in argv):
        print(USAGE)
        return 0
    try:
        cfg = make_classify_config(parse_overrides(argv))
        data = load_dataset(cfg.data, cfg.data_dir)
        out = prepare_out_dir(cfg)
    except ConfigError as e:  # DataError is one: a missing or malformed file
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        run(cfg, out, data)
    except KeyboardInterrupt:
        return 130
    except Diverged as e:
        print(f"error: {e}; metrics so far are in {out}", file=sys.stderr)
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
