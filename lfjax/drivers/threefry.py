"""The command lines' CPU lowering of jax's threefry PRNG: unrolled, as on every other backend.

jax lowers threefry's 20 rounds on CPU as a 5-step rolled loop (to compile
faster). In a train chunk every random draw (the replay's indices, the epsilon
coin, the minibatch shuffle) is then an XLA while loop, and on this CPU those
loops were 5.8 of an update's ops and, with the 13 tuple copies per iteration,
~390 of the 876 ops an LF replay update ran (``python -m benchmarks.chunk_trace``,
benchmarks/NOTES.md, 33rd session). Unrolled, the update runs 345 ops; the bits
are the same (the same uint32 rounds, in the same order), so every number is
(tested). The price is compile time: a first chunk (compile included) took 0-4.6 s
longer in 7 of 9 pairs (``python -m benchmarks.threefry_ab``, its ``first_chunk_s``).

It changes a lowering rule for the whole process, so only command lines call it
(``python -m lfjax.train``, ``experiments.run``, the benchmarks); the library
(``make_train``) leaves jax alone, and gives the same numbers either way.
"""

from __future__ import annotations

import functools
import os

ENV = "LFJAX_THREEFRY"  # "rolled": keep jax's CPU lowering (benchmarks.threefry_ab's baseline)


@functools.cache
def unroll_threefry_on_cpu() -> bool:
    """Lower threefry on CPU as jax does elsewhere (unrolled); once per process, before
    the first compile. Returns whether it is in effect: False with ``LFJAX_THREEFRY=rolled``,
    or where this jax has moved the (private) names; jax's own lowering then stands, with
    the same numbers."""
    if os.environ.get(ENV, "").strip().lower() == "rolled":
        return False
    try:
        from jax._src.interpreters import mlir
        from jax._src.random import threefry2x32 as tf

        mlir.register_lowering(tf.threefry2x32_p, tf._threefry2x32_lowering_rule, platform="cpu")
    except (ImportError, AttributeError):
        return False
    return True
