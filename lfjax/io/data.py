"""Classification data sets from their standard files (no download at run time).

- ``digits``: scikit-learn's 8x8 digits (1,797 images, shipped inside the
  package), split 80/20 by a fixed permutation;
- ``mnist``: the four IDX files (``train-images-idx3-ubyte`` etc., gzipped or
  not) in ``data_dir`` (or ``data_dir/mnist``, ``data_dir/MNIST/raw``);
- ``cifar10``: the python batches (``data_batch_1..5``, ``test_batch``) in
  ``data_dir`` (or ``data_dir/cifar-10-batches-py``), or the
  ``cifar-10-python.tar.gz`` archive itself.

A missing or malformed file raises :class:`DataError` (a
:class:`~lfjax.config.ConfigError`): one line naming the file, which the CLI
prints as is. Images come back flattened, float32, scaled to [0, 1].
"""

from __future__ import annotations

import gzip
import io
import pickle
import struct
import tarfile
from pathlib import Path
from typing import NamedTuple

import numpy as np

from lfjax.config import ConfigError

DATASETS = ("digits", "mnist", "cifar10")

MNIST_FILES = {
    "x_train": "train-images-idx3-ubyte",
    "y_train": "train-labels-idx1-ubyte",
    "x_test": "t10k-images-idx3-ubyte",
    "y_test": "t10k-labels-idx1-ubyte",
}
CIFAR_TRAIN = tuple(f"data_batch_{i}" for i in range(1, 6))
CIFAR_TEST = "test_batch"
CIFAR_ARCHIVE = "cifar-10-python.tar.gz"

# The IDX type byte -> numpy dtype (big-endian, as the format stores them).
_IDX_DTYPES = {0x08: ">u1", 0x09: ">i1", 0x0B: ">i2", 0x0C: ">i4", 0x0D: ">f4", 0x0E: ">f8"}


class DataError(ConfigError):
    """A data file that is missing or not in its format; one line, shown as is."""


class Dataset(NamedTuple):
    name: str
    x_train: np.ndarray  # [N, D] float32 in [0, 1]
    y_train: np.ndarray  # [N] int32
    x_test: np.ndarray
    y_test: np.ndarray
    num_classes: int
    image_shape: tuple[int, ...]  # one image before flattening (H, W) or (H, W, C)


# ---------------------------------------------------------------------------
# IDX (MNIST)
# ---------------------------------------------------------------------------


def _read_bytes(path: Path) -> bytes:
    raw = path.read_bytes()
    if raw[:2] == b"\x1f\x8b":  # gzip's magic, whatever the file is called
        try:
            return gzip.decompress(raw)
        except (OSError, EOFError) as e:
            raise DataError(f"{path}: a damaged gzip file ({e})") from None
    return raw


def parse_idx(raw: bytes, name: str = "<bytes>") -> np.ndarray:
    """An IDX array: 2 zero bytes, a type byte, the number of dims, dims as big-endian int32, data."""
    if len(raw) < 4 or raw[0] != 0 or raw[1] != 0 or raw[2] not in _IDX_DTYPES:
        raise DataError(f"{name}: not an IDX file (bad magic number {raw[:4].hex() or 'empty'})")
    ndim = raw[3]
    header = 4 + 4 * ndim
    if ndim == 0 or len(raw) < header:
        raise DataError(f"{name}: truncated IDX header ({len(raw)} bytes, {ndim} dims)")
    dims = struct.unpack(f">{ndim}I", raw[4:header])
    dtype = np.dtype(_IDX_DTYPES[raw[2]])
    expected = header + int(np.prod(dims)) * dtype.itemsize
    if len(raw) != expected:
        raise DataError(f"{name}: IDX dims {list(dims)} need {expected} bytes, the file has {len(raw)}")
    return np.frombuffer(raw, dtype, offset=header).reshape(dims).astype(dtype.newbyteorder("="))


def load_idx(path: Path) -> np.ndarray:
    return parse_idx(_read_bytes(path), str(path))


def write_idx(path: Path, array: np.ndarray, compress: bool = False) -> None:
    """Write ``array`` (uint8) as an IDX file; the inverse of :func:`load_idx` (tests, conversions)."""
    a = np.ascontiguousarray(array, np.uint8)
    raw = bytes([0, 0, 0x08, a.ndim]) + struct.pack(f">{a.ndim}I", *a.shape) + a.tobytes()
    Path(path).write_bytes(gzip.compress(raw) if compress else raw)


def _find_mnist(data_dir: Path) -> dict[str, Path]:
    dirs = [data_dir, data_dir / "mnist", data_dir / "MNIST" / "raw"]
    for d in dirs:
        found = {}
        for key, stem in MNIST_FILES.items():
            # the files as distributed, unpacked, or with a dot (some mirrors' spelling)
            names = (stem + ".gz", stem, stem.replace("-idx", ".idx"), stem.replace("-idx", ".idx") + ".gz")
            hit = next((d / n for n in names if (d / n).is_file()), None)
            if hit is not None:
                found[key] = hit
        if len(found) == len(MNIST_FILES):
            return found
    raise DataError(
        f"data=mnist: data_dir={str(data_dir)!r} lacks the MNIST files; expected "
        f"{', '.join(v + '[.gz]' for v in MNIST_FILES.values())} there (or in its mnist/ or MNIST/raw/)"
    )


def load_mnist(data_dir: str | Path) -> Dataset:
    paths = _find_mnist(Path(data_dir))
    arrays = {k: load_idx(p) for k, p in paths.items()}
    for split in ("train", "test"):
        x, y = arrays[f"x_{split}"], arrays[f"y_{split}"]
        if x.ndim != 3 or y.ndim != 1 or x.shape[0] != y.shape[0]:
            raise DataError(
                f"{paths[f'x_{split}']}: images {list(x.shape)} do not match the labels {list(y.shape)} "
                f"of {paths[f'y_{split}']} (expected [N, 28, 28] and [N])"
            )
        if y.size and (y.min() < 0 or y.max() > 9):
            raise DataError(f"{paths[f'y_{split}']}: labels outside 0..9")
    return Dataset(
        name="mnist",
        x_train=_flat01(arrays["x_train"], 255.0),
        y_train=arrays["y_train"].astype(np.int32),
        x_test=_flat01(arrays["x_test"], 255.0),
        y_test=arrays["y_test"].astype(np.int32),
        num_classes=10,
        image_shape=tuple(arrays["x_train"].shape[1:]),
    )


# ---------------------------------------------------------------------------
# CIFAR-10 python batches
# ---------------------------------------------------------------------------


class _NumpyOnlyUnpickler(pickle.Unpickler):
    """The batches hold a dict of bytes, lists and one uint8 array: refuse any other global,
    so that a file that is not a CIFAR batch cannot run code when it is read."""

    _ALLOWED = {
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("_codecs", "encode"),  # how Python 3 writes bytes in a protocol-2 pickle
    }

    def find_class(self, module, name):
        if (module, name) not in self._ALLOWED:
            raise pickle.UnpicklingError(f"global {module}.{name} is not allowed")
        return super().find_class(module, name)


def parse_cifar_batch(raw: bytes, name: str = "<bytes>") -> tuple[np.ndarray, np.ndarray]:
    """One python batch -> (images [N, 32, 32, 3] uint8, labels [N])."""
    try:
        batch = _NumpyOnlyUnpickler(io.BytesIO(raw), encoding="bytes").load()
    except Exception as e:  # pickle raises many kinds on garbage
        raise DataError(f"{name}: not a CIFAR-10 python batch ({type(e).__name__}: {e})") from None
    if not isinstance(batch, dict) or b"data" not in batch or b"labels" not in batch:
        raise DataError(f"{name}: not a CIFAR-10 python batch (no b'data' and b'labels' entries)")
    data = np.asarray(batch[b"data"])
    labels = np.asarray(batch[b"labels"])
    if data.ndim != 2 or data.shape[1] != 3072 or labels.shape != (data.shape[0],):
        raise DataError(f"{name}: data {list(data.shape)} and labels {list(labels.shape)}; expected [N, 3072] and [N]")
    if labels.size and (labels.min() < 0 or labels.max() > 9):
        raise DataError(f"{name}: labels outside 0..9")
    # rows are 1024 red, 1024 green, 1024 blue values of a 32x32 image
    images = data.astype(np.uint8).reshape(-1, 3, 32, 32).transpose(0, 2, 3, 1)
    return images, labels.astype(np.int32)


def _cifar_sources(data_dir: Path) -> dict[str, tuple[str, bytes]]:
    names = (*CIFAR_TRAIN, CIFAR_TEST)
    for d in (data_dir, data_dir / "cifar-10-batches-py"):
        if all((d / n).is_file() for n in names):
            return {n: (str(d / n), (d / n).read_bytes()) for n in names}
    archive = data_dir / CIFAR_ARCHIVE
    if archive.is_file():
        try:
            with tarfile.open(archive) as tar:
                members = {Path(m.name).name: m for m in tar.getmembers() if m.isfile()}
                missing = [n for n in names if n not in members]
                if missing:
                    raise DataError(f"{archive}: the archive lacks {', '.join(missing)}")
                return {n: (f"{archive}:{members[n].name}", tar.extractfile(members[n]).read()) for n in names}
        except (tarfile.TarError, OSError, EOFError) as e:
            raise DataError(f"{archive}: not a readable tar.gz ({e})") from None
    raise DataError(
        f"data=cifar10: data_dir={str(data_dir)!r} lacks the CIFAR-10 python batches; expected "
        f"{', '.join(names)} there (or in its cifar-10-batches-py/), or {CIFAR_ARCHIVE}"
    )


def load_cifar10(data_dir: str | Path) -> Dataset:
    src = _cifar_sources(Path(data_dir))
    train = [parse_cifar_batch(src[n][1], src[n][0]) for n in CIFAR_TRAIN]
    x_test, y_test = parse_cifar_batch(src[CIFAR_TEST][1], src[CIFAR_TEST][0])
    x_train = np.concatenate([x for x, _ in train])
    return Dataset(
        name="cifar10",
        x_train=_flat01(x_train, 255.0),
        y_train=np.concatenate([y for _, y in train]),
        x_test=_flat01(x_test, 255.0),
        y_test=y_test,
        num_classes=10,
        image_shape=(32, 32, 3),
    )


# ---------------------------------------------------------------------------
# scikit-learn's digits
# ---------------------------------------------------------------------------


def load_digits(test_fraction: float = 0.2, split_seed: int = 0) -> Dataset:
    """The 8x8 digits; the split is a fixed permutation (the same test set for every run)."""
    from sklearn.datasets import load_digits as sk_load_digits

    d = sk_load_digits()
    x = d.data.astype(np.float32) / 16.0  # pixel values are 0..16
    y = d.target.astype(np.int32)
    perm = np.random.default_rng(split_seed).permutation(len(y))
    n_test = int(round(test_fraction * len(y)))
    test, train = perm[:n_test], perm[n_test:]
    return Dataset("digits", x[train], y[train], x[test], y[test], 10, (8, 8))


def _flat01(images: np.ndarray, scale: float) -> np.ndarray:
    return images.reshape(images.shape[0], -1).astype(np.float32) / scale


def load_dataset(name: str, data_dir: str = "") -> Dataset:
    if name == "digits":
        return load_digits()
    if not data_dir:
        raise DataError(f"data={name}: give data_dir=DIR, the folder holding its files (nothing is downloaded)")
    if not Path(data_dir).is_dir():
        raise DataError(f"data_dir={data_dir!r}: no such directory")
    return load_mnist(data_dir) if name == "mnist" else load_cifar10(data_dir)
