"""Where a train chunk's wall-clock goes, as the CLI runs it (issue 15's profiler step).

``python -m benchmarks.chunk_trace [--env breakout] [--agent lf] [--learner replay]
[--matmul-dtype float32] [--steps 8000] [--top 15] [key=value ...]``

:mod:`benchmarks.profile_update` times one update alone, in a scan of updates;
this times the driver's own train chunk (acting, replay writes and samples,
updates, target syncs), one seed at the cpu preset (``key=value`` overrides
it), under ``jax.profiler.trace``. XLA's CPU runtime records one event per
executed op on each of its intra-op threads; read back, they give:

- the chunk's wall, untraced and traced (the trace's own cost is the gap);
- *busy*: the time at least one op runs (the union of the op intervals over
  both threads), against the traced wall: what is left is the runtime between
  ops (dispatch, loop conditions), which no op's speed can win back;
- *parallelism*: the summed op time over busy, i.e. how many threads work at once;
- the ops per update and their time by class: ``dot`` (a fusion around a
  matmul or convolution, YNNPACK's or XLA's), ``reduce``, ``copy``, ``while``
  (loops the program keeps: the PRNG's), ``cond``, the other fusions;
- the costliest ops, with their shape and the jax operation they came from.

Timings want the machine alone; the op counts are exact either way.
"""

from __future__ import annotations

import argparse
import collections
import re
import tempfile
import time
from pathlib import Path

import jax

from benchmarks.profile_update import _RUNTIME, kind_of
from lfjax.config import ConfigError, make_config, parse_overrides
from lfjax.drivers import driver

# the runtime's own spans, and its waits: a wait sits inside the op that waits
RUNTIME = (*_RUNTIME, "SlinkyThreadPool")
_CALL_PREFIX = re.compile(r"^.*closed_call/")  # the chunk's scans: the same for every op


def union_ns(intervals: list[tuple[int, int]]) -> int:
    """The length of the union of ``[start, end)`` intervals."""
    total, end = 0, None
    for a, b in sorted(intervals):
        if end is None or a > end:
            total += b - a
            end = b
        elif b > end:
            total += b - end
            end = b
    return total


def hlo_ops(hlo_text: str) -> dict[str, dict]:
    """Each HLO instruction of a compiled program -> ``shape``, ``cls`` (its class, as
    in the module doc) and ``origin`` (the jax operation it came from; for a fusion,
    its fused computation's root's)."""
    comps: dict[str, list[str]] = {}
    current = None
    for line in hlo_text.splitlines():
        m = re.match(r"^(?:ENTRY )?%([\w.\-]+) ", line)
        if m and line.rstrip().endswith("{"):
            current = comps.setdefault(m.group(1), [])
        elif current is not None and line.startswith("  "):
            current.append(line)

    def origin(lines: list[str]) -> str:
        names = [m.group(1) for ln in lines for m in [re.search(r'op_name="([^"]*)"', ln)] if m]
        return _CALL_PREFIX.sub("", names[-1]) if names else "?"

    out = {}
    for lines in comps.values():
        for ln in lines:
            m = re.match(r"\s+(?:ROOT )?%([\w.\-]+) = (\S+) ([\w\-]+)\(", ln)
            if not m:
                continue
            name, shape, opcode = m.groups()
            called = re.search(r"calls=%([\w.\-]+)", ln)
            body = comps.get(called.group(1), []) if called else [ln]
            text = "\n".join(body)
            if re.search(r" (dot|convolution)\(", text) or opcode in ("dot", "convolution"):
                cls = "dot"
            elif re.search(r" reduce\(", text) or opcode == "reduce":
                cls = "reduce"
            elif opcode in ("copy", "while", "cond", "conditional"):
                cls = "cond" if opcode == "conditional" else opcode
            else:
                cls = "other fusion" if opcode == "fusion" else opcode
            out[name] = dict(shape=shape, cls=cls, origin=origin(body))
    return out


def thread_events(data) -> list[list[tuple[str, int, int]]]:
    """Per XLA intra-op thread of a ``ProfileData``: its ops as ``(name, start_ns, end_ns)``."""
    threads = []
    for plane in data.planes:
        for line in plane.lines:
            if line.name.startswith("tf_XLAEigen"):
                evs = [(e.name, e.start_ns, e.start_ns + e.duration_ns) for e in line.events]
                threads.append([e for e in evs if not e[0].startswith(RUNTIME)])
    return threads


def trace_chunk(cfg, chunks: int = 1) -> dict:
    """One seed's train chunks after warm-up and compile: one timed without the
    trace, then ``chunks`` under it; the ops they ran, per thread."""
    s = driver.setup(cfg)
    carry = driver.warm_up(s, driver.initial(s))
    carry, m = driver.step(s, carry)  # compiles
    jax.block_until_ready(m)
    t0 = time.perf_counter()
    carry, m = driver.step(s, carry)
    jax.block_until_ready(m)
    untraced = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            t0 = time.perf_counter()
            for _ in range(chunks):
                carry, m = driver.step(s, carry)
                jax.block_until_ready(m)
            traced = (time.perf_counter() - t0) / chunks
        data = jax.profiler.ProfileData.from_file(str(next(Path(d).rglob("*.xplane.pb"))))
        threads = thread_events(data)
    hlo = s.fns.train_chunk.lower(carry.state, carry.chunk).compile().as_text()
    shape = s.trainer.shape
    return dict(
        cfg=cfg,
        chunks=chunks,
        chunk_steps=shape.chunk_steps,
        updates=shape.blocks_per_chunk * shape.updates_per_block * chunks,
        untraced_s=untraced,
        traced_s=traced,
        threads=threads,
        ops=hlo_ops(hlo),
    )


def summary(res: dict) -> dict:
    """The numbers :func:`report` prints: per chunk, per update, by class and by op."""
    events = [e for t in res["threads"] for e in t]
    n, per = res["chunks"], res["updates"]
    busy = union_ns([(a, b) for _, a, b in events]) / n / 1e9
    summed = sum(b - a for _, a, b in events) / n / 1e9
    by_op_ns, by_op_n = collections.Counter(), collections.Counter()
    for name, a, b in events:
        by_op_ns[name] += b - a
        by_op_n[name] += 1
    by_cls_ns, by_cls_n = collections.Counter(), collections.Counter()
    for name, v in by_op_ns.items():
        info = res["ops"].get(name)
        cls = info["cls"] if info else kind_of(name)
        by_cls_ns[cls] += v
        by_cls_n[cls] += by_op_n[name]
    return dict(
        env_steps_per_s=res["chunk_steps"] / res["untraced_s"],
        untraced_s=res["untraced_s"],
        traced_s=res["traced_s"],
        busy_s=busy,
        op_s=summed,
        idle_frac=1 - busy / res["traced_s"],
        parallelism=summed / busy if busy else 0.0,
        ops_per_update=len(events) / per,
        op_ms_per_update=summed * n / per * 1e3,
        by_class={k: (by_cls_n[k] / per, v / per / 1e6) for k, v in by_cls_ns.most_common()},
        by_op=[(k, by_op_n[k] / per, v / per / 1e6) for k, v in by_op_ns.most_common()],
    )


def report(res: dict, top: int = 15) -> str:
    sm, cfg = summary(res), res["cfg"]
    lines = [
        f"{cfg.env} {cfg.agent} learner={cfg.learner} matmul_dtype={cfg.matmul_dtype} layers={list(cfg.layers)}"
        f" batch={cfg.batch_size}: a chunk of {res['chunk_steps']:,} env steps, "
        f"{res['updates'] // res['chunks']:,} updates",
        f"wall untraced {sm['untraced_s']:.3f} s ({sm['env_steps_per_s']:,.0f} env steps/s), traced "
        f"{sm['traced_s']:.3f} s; ops busy {sm['busy_s']:.3f} s (idle {sm['idle_frac']:.1%} of the traced wall), "
        f"op time {sm['op_s']:.3f} s (parallelism {sm['parallelism']:.2f})",
        f"{sm['ops_per_update']:.0f} ops per update, {sm['op_ms_per_update']:.3f} ms of op time per update "
        "(both threads; acting and replay included)",
        "",
        "| class | ops per update | ms per update |",
        "|---|---|---|",
    ]
    lines += [f"| {k} | {c:.1f} | {ms:.3f} |" for k, (c, ms) in sm["by_class"].items()]
    lines += ["", "| op | class | shape | per update | ms per update | from |", "|---|---|---|---|---|---|"]
    for name, count, ms in sm["by_op"][:top]:
        info = res["ops"].get(name, dict(cls=kind_of(name), shape="", origin="?"))
        lines.append(f"| {name} | {info['cls']} | {info['shape']} | {count:g} | {ms:.3f} | {info['origin'][-70:]} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="breakout")
    ap.add_argument("--agent", default="lf")
    ap.add_argument("--learner", default="replay")
    ap.add_argument("--matmul-dtype", default="float32")
    ap.add_argument("--steps", type=int, default=8000, help="env steps per chunk (log_interval)")
    ap.add_argument("--chunks", type=int, default=1, help="chunks traced")
    ap.add_argument("--top", type=int, default=15)
    ap.add_argument("overrides", nargs="*", help="key=value config overrides")
    args = ap.parse_args(argv)
    try:
        over = dict(
            env=args.env,
            preset="cpu",
            agent=args.agent,
            learner=args.learner,
            matmul_dtype=args.matmul_dtype,
            progress=False,
            data_shards=1,
            log_interval=args.steps,
            learning_starts=args.steps,
            total_steps=args.steps * 6,
        )
        over.update(parse_overrides(args.overrides))
        cfg = make_config(over)
    except ConfigError as e:
        raise SystemExit(f"chunk_trace: {e}") from None
    print(report(trace_chunk(cfg, args.chunks), args.top))


if __name__ == "__main__":
    main()
