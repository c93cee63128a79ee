"""Supervised Local-Forward (lfjax.classify, lfjax.io.data): loaders on tiny files in the
real formats, no error crossing cells, vmap == per-cell loop, a digits accuracy floor,
and the CLI (outputs, the pure train's numbers, bad input)."""

import dataclasses
import gzip
import json
import pickle
import struct
import subprocess
import sys
import tarfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lfjax import classify
from lfjax.io import data
from lfjax.kernels.cells import cell_apply
from lfjax.kernels.network import cells_of, init_network

# ---------------------------------------------------------------------------
# Loaders: files written here byte by byte in the formats as distributed
# ---------------------------------------------------------------------------


def idx_bytes(a: np.ndarray) -> bytes:
    """IDX as LeCun's page describes it: 0, 0, type 0x08 (ubyte), ndim, dims (big-endian u32), data."""
    return bytes([0, 0, 8, a.ndim]) + b"".join(struct.pack(">I", n) for n in a.shape) + a.astype(np.uint8).tobytes()


def write_mnist(d, n_train=6, n_test=4, gz=True, seed=0):
    rng = np.random.default_rng(seed)
    arrays = {
        "train-images-idx3-ubyte": rng.integers(0, 256, (n_train, 28, 28)),
        "train-labels-idx1-ubyte": rng.integers(0, 10, n_train),
        "t10k-images-idx3-ubyte": rng.integers(0, 256, (n_test, 28, 28)),
        "t10k-labels-idx1-ubyte": rng.integers(0, 10, n_test),
    }
    for name, a in arrays.items():
        raw = idx_bytes(a)
        (d / (name + ".gz" if gz else name)).write_bytes(gzip.compress(raw) if gz else raw)
    return arrays


@pytest.mark.parametrize("gz", [True, False], ids=["gz", "plain"])
def test_mnist_idx_loader(tmp_path, gz):
    arrays = write_mnist(tmp_path, gz=gz)
    ds = data.load_mnist(tmp_path)
    assert ds.x_train.shape == (6, 784) and ds.x_test.shape == (4, 784)
    assert ds.x_train.dtype == np.float32 and ds.y_train.dtype == np.int32
    np.testing.assert_array_equal(ds.x_train * 255.0, arrays["train-images-idx3-ubyte"].reshape(6, -1))
    np.testing.assert_array_equal(ds.y_test, arrays["t10k-labels-idx1-ubyte"])
    assert ds.num_classes == 10 and ds.image_shape == (28, 28)


def test_mnist_in_a_subfolder_and_missing_files(tmp_path):
    (tmp_path / "mnist").mkdir()
    write_mnist(tmp_path / "mnist")
    assert data.load_mnist(tmp_path).x_train.shape == (6, 784)
    (tmp_path / "mnist" / "t10k-labels-idx1-ubyte.gz").unlink()
    with pytest.raises(data.DataError, match="t10k-labels-idx1-ubyte") as e:
        data.load_mnist(tmp_path)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize(
    "raw, match",
    [
        (b"\x00\x00\x08\x03\x00\x00\x00\x02", "truncated IDX header"),
        (b"PK\x03\x04garbage-garbage", "not an IDX file"),
        (idx_bytes(np.zeros((6, 28, 28)))[:-5], "need"),
        (b"\x1f\x8b\x08\x00broken", "damaged gzip"),
    ],
    ids=["short-header", "not-idx", "truncated-data", "bad-gzip"],
)
def test_malformed_idx_names_the_file(tmp_path, raw, match):
    write_mnist(tmp_path)
    bad = tmp_path / "train-images-idx3-ubyte.gz"
    bad.write_bytes(raw)
    with pytest.raises(data.DataError, match=match) as e:
        data.load_mnist(tmp_path)
    assert str(bad) in str(e.value) and "\n" not in str(e.value)


def cifar_batch(n, seed):
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 256, (n, 32, 32, 3)).astype(np.uint8)
    # the python batches store each image as 1024 red, 1024 green, 1024 blue bytes, row-major
    rows = images.transpose(0, 3, 1, 2).reshape(n, 3072)
    labels = rng.integers(0, 10, n).tolist()
    batch = {b"batch_label": b"testing", b"labels": labels, b"data": rows, b"filenames": [b"x.png"] * n}
    return images, np.asarray(labels), pickle.dumps(batch, protocol=2)


def write_cifar(d):
    names = [*data.CIFAR_TRAIN, data.CIFAR_TEST]
    out = {}
    for i, name in enumerate(names):
        out[name] = cifar_batch(3, i)
        (d / name).write_bytes(out[name][2])
    return out


def test_cifar_batches_loader(tmp_path):
    sub = tmp_path / "cifar-10-batches-py"
    sub.mkdir()
    batches = write_cifar(sub)
    ds = data.load_cifar10(tmp_path)
    assert ds.x_train.shape == (15, 3072) and ds.x_test.shape == (3, 3072)
    imgs = np.concatenate([batches[n][0] for n in data.CIFAR_TRAIN])
    np.testing.assert_array_equal(ds.x_train.reshape(15, 32, 32, 3) * 255.0, imgs)
    np.testing.assert_array_equal(ds.y_test, batches["test_batch"][1])
    assert ds.image_shape == (32, 32, 3)


def test_cifar_from_the_archive(tmp_path):
    src = tmp_path / "src" / "cifar-10-batches-py"
    src.mkdir(parents=True)
    batches = write_cifar(src)
    d = tmp_path / "d"
    d.mkdir()
    with tarfile.open(d / data.CIFAR_ARCHIVE, "w:gz") as tar:
        tar.add(src, arcname="cifar-10-batches-py")
    ds = data.load_cifar10(d)
    np.testing.assert_array_equal(ds.x_test.reshape(3, 32, 32, 3) * 255.0, batches["test_batch"][0])


def test_cifar_missing_and_malformed(tmp_path):
    with pytest.raises(data.DataError, match="data_batch_1.*test_batch"):
        data.load_cifar10(tmp_path)
    write_cifar(tmp_path)
    (tmp_path / "data_batch_3").write_bytes(b"not a pickle at all")
    with pytest.raises(data.DataError, match="data_batch_3") as e:
        data.load_cifar10(tmp_path)
    assert "\n" not in str(e.value)
    # a pickle that would run code is refused, not executed
    (tmp_path / "data_batch_3").write_bytes(pickle.dumps(print, protocol=2))
    with pytest.raises(data.DataError, match="not allowed"):
        data.load_cifar10(tmp_path)


def test_digits_split_is_fixed():
    a, b = data.load_digits(), data.load_digits()
    assert a.x_train.shape == (1438, 64) and a.x_test.shape == (359, 64)
    np.testing.assert_array_equal(a.y_test, b.y_test)
    assert 0.0 <= a.x_train.min() and a.x_train.max() <= 1.0


# ---------------------------------------------------------------------------
# Local learning: no error crosses cells; vmap == per-cell loop
# ---------------------------------------------------------------------------

CASES = [
    dict(model="lf", presentations=1),
    dict(model="lf", presentations=3),  # forward connections from the previous presentation
    dict(model="ad", presentations=1),
    dict(model="ad", presentations=2),  # forward + recurrent + input skip
]


def setup(case, loss="ce", widths=(6, 5, 3), obs_dim=7, k=4, b=9):
    cfg = classify.make_classify_config(layers=widths, loss=loss, **case)
    spec = classify.net_spec(cfg, obs_dim, k)
    params = init_network(jax.random.key(0), spec)
    x = jax.random.uniform(jax.random.key(1), (b, obs_dim))
    y = jax.random.randint(jax.random.key(2), (b,), 0, k)
    return cfg, spec, params, x, y


@pytest.mark.parametrize("loss", ["ce", "mse"])
@pytest.mark.parametrize("case", CASES, ids=lambda c: f"{c['model']}-p{c['presentations']}")
def test_no_gradient_crosses_cells(case, loss):
    cfg, spec, params, x, y = setup(case, loss)

    def losses(p):
        return classify.network_losses(p, spec, x, y, cfg.loss, cfg.presentations)

    jac = jax.jacrev(losses)(params)  # leaves [L (loss), L (param slice), ...]
    L = spec.num_cells
    for name, j in jac.items():
        for l in range(L):
            for m in range(L):
                if l != m:
                    assert np.all(np.asarray(j[l, m]) == 0.0), f"d loss_{l} / d {name}[{m}] is not exactly zero"
            if name in ("w_in", "w_q", "w_z1"):
                assert np.any(np.asarray(j[l, l]) != 0.0), f"cell {l} does not learn {name} from its own loss"
    # the vmapped local gradients are the diagonal blocks
    u = jax.vmap(classify.present, in_axes=(None, None, 0, None))(params, spec, x, cfg.presentations).u
    grads, loss_l, _ = classify.local_grads(params, spec, u, y, cfg.loss)
    np.testing.assert_allclose(loss_l, losses(params), rtol=1e-5, atol=1e-6)
    for name, j in jac.items():
        np.testing.assert_allclose(grads[name], np.stack([j[l, l] for l in range(L)]), rtol=1e-4, atol=1e-6)


def test_the_jacobian_check_can_fail():
    """Control: the same stack without stop_gradient on the cell below does couple the cells."""
    _, spec, params, x, y = setup(CASES[0])

    def leaky(p):
        below, out = x, []
        for p_l in cells_of(p, spec):
            h, q = jax.vmap(lambda u, p_l=p_l: cell_apply(p_l, u, spec.cell))(below)
            out.append(classify.score_loss(q, y, "ce"))
            below = h
        return jnp.stack(out)

    jac = jax.jacrev(leaky)(params)
    assert np.any(np.asarray(jac["w_in"][1, 0]) != 0.0)


@pytest.mark.parametrize("case", CASES, ids=lambda c: f"{c['model']}-p{c['presentations']}")
def test_vmapped_update_equals_per_cell_loop(case):
    cfg, spec, params, x, y = setup(case)
    u = jax.vmap(classify.present, in_axes=(None, None, 0, None))(params, spec, x, cfg.presentations).u
    g_v, loss_v, acc_v = jax.jit(classify.local_grads, static_argnums=(1, 4))(params, spec, u, y, "ce")
    g_l, loss_l, acc_l = classify.local_grads_looped(params, spec, u, y, "ce")
    np.testing.assert_allclose(loss_v, loss_l, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(acc_v, acc_l)
    for name in g_v:
        np.testing.assert_allclose(g_v[name], g_l[name], rtol=1e-4, atol=1e-6, err_msg=name)

    # and whole optimiser steps: vmap over cells vs cell by cell at their own widths
    def steps(layer_update):
        c = dataclasses.replace(cfg, layer_update=layer_update)
        model = classify.make_cell_model(c, x.shape[1], 4, total_updates=10)
        p, s = params, model.init_opt(params)
        for _ in range(3):
            p, s, loss, _ = jax.jit(model.step)(p, s, x, y)
        return p

    p_v, p_l = steps("vmap"), steps("loop")
    for name in p_v:
        np.testing.assert_allclose(p_v[name], p_l[name], rtol=1e-4, atol=1e-5, err_msg=name)
    # padding stays inert: the padded units' weights never move from zero
    for l, w in enumerate(spec.widths):
        assert np.all(np.asarray(p_v["w_in"][l, :, w:]) == 0.0)
        assert np.all(np.asarray(p_v["w_in"][l, spec.input_dim(l) :]) == 0.0)


# ---------------------------------------------------------------------------
# Learning: a digits floor, and the backprop baseline in the same harness
# ---------------------------------------------------------------------------

DIGITS_FLOOR = 0.97  # issue 17's target for LF on the 359 held-out digits


def test_lf_learns_digits_to_the_floor():
    cfg = classify.make_classify_config(data="digits", model="lf")  # the default run
    clf = classify.make_classifier(cfg, data.load_digits())
    state, m = jax.jit(jax.vmap(clf.train))(classify.seed_keys(0, 1))
    acc = float(m.test_acc[0, -1])
    per_cell = np.asarray(m.test_acc_cell[0, -1])
    assert acc >= DIGITS_FLOOR, f"LF digits test accuracy {acc:.4f} < {DIGITS_FLOOR}"
    assert per_cell.shape == (2,) and np.all(per_cell >= 0.9), per_cell
    # accuracy rose over training: the first epoch's is lower than the last's
    assert float(m.test_acc[0, 0]) < acc


def test_backprop_mlp_is_matched_and_learns():
    cfg = classify.make_classify_config(data="digits", model="backprop", layers=(64, 64), epochs=10)
    ds = data.load_digits()
    clf = classify.make_classifier(cfg, ds)
    lf_params = classify.make_classifier(dataclasses.replace(cfg, model="lf"), ds).model.num_params
    assert clf.mlp_matched_to == lf_params
    assert abs(clf.model.num_params - lf_params) / lf_params < 0.02
    _, m = jax.jit(jax.vmap(clf.train))(classify.seed_keys(0, 1))
    assert m.test_acc.shape == (1, 10) and m.test_acc_cell.shape == (1, 10, 1)
    assert float(m.test_acc[0, -1]) > 0.9


# ---------------------------------------------------------------------------
# The CLI
# ---------------------------------------------------------------------------

SMALL = ["data=digits", "layers=[16,16]", "epochs=2", "num_seeds=2", "progress=false"]


def test_cli_outputs_and_the_pure_train(tmp_path):
    out = tmp_path / "run"
    assert classify.main([*SMALL, f"out={out}"]) == 0
    for f in ("config.json", "metrics.csv", "summary.json", "params.msgpack"):
        assert (out / f).is_file(), f
    summary = json.loads((out / "summary.json").read_text())
    for key in ("data", "model", "num_seeds", "test_accuracy", "test_accuracy_per_cell", "num_params"):
        assert key in summary
    assert len(summary["test_accuracy"]) == 2 and len(summary["test_accuracy_per_cell"][0]) == 2
    rows = (out / "metrics.csv").read_text().splitlines()
    assert rows[0].startswith("seed,epoch,train_loss_cell0") and len(rows) == 1 + 2 * 2
    cfg = classify.make_classify_config(json.loads((out / "config.json").read_text()))
    # the CLI (epoch by epoch) gives the numbers of the pure train (one scan), same keys
    _, m = jax.jit(jax.vmap(classify.make_classifier(cfg, data.load_digits()).train))(classify.seed_keys(0, 2))
    np.testing.assert_allclose(summary["test_accuracy"], np.asarray(m.test_acc[:, -1]), atol=1e-6)
    # an out dir with files is refused
    assert classify.main([*SMALL, f"out={out}"]) == 2


@pytest.mark.parametrize(
    "args, match",
    [
        (["dataa=digits"], "unknown key 'dataa' (did you mean data?)"),
        (["data=svhn"], "data='svhn' is not accepted; choose one of: digits, mnist, cifar10"),
        (["model=dqn"], "model='dqn' is not accepted; choose one of: lf, ad, backprop"),
        (["loss=hinge"], "loss='hinge' is not accepted; choose one of: ce, mse"),
        (["epochs=0"], "epochs=0: must be >= 1"),
        (["lr=fast"], "lr='fast': expected a number"),
        (["layers=[]"], "layers=[]: need at least one cell"),
        (["data=mnist"], "data=mnist: give data_dir=DIR"),
        (["data=cifar10", "data_dir={tmp}"], "expected data_batch_1"),
        (["data=mnist", "data_dir={tmp}/nope"], "no such directory"),
        (["epochs"], "is not key=value"),
    ],
)
def test_cli_bad_input(tmp_path, capsys, args, match):
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    assert classify.main([*args, f"out={tmp_path / 'o'}"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and match in err and "\n" not in err, err


def test_cli_malformed_file_is_one_line_no_traceback(tmp_path):
    write_mnist(tmp_path)
    (tmp_path / "t10k-images-idx3-ubyte.gz").write_bytes(b"\x00\x00\x08\x03trash")
    r = subprocess.run(
        [sys.executable, "-m", "lfjax.classify", "data=mnist", f"data_dir={tmp_path}", f"out={tmp_path / 'o'}"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "t10k-images-idx3-ubyte.gz" in lines[0] and "Traceback" not in r.stderr
