"""``python -m experiments.run NAME budget=cpu|paper|tiny [games=a,b] [agents=x,y] [root=DIR] [cpu_devices=auto|N]``
``[time_limit=90m]``

Runs every (game, variant) of experiment NAME that is not finished yet, one
``lfjax`` run per pair with all seeds vmapped in one jit, then rewrites the
figures and RESULTS.md from whatever runs exist. ``cpu_devices``: the process
splits the CPU into that many XLA devices and shards each run's seeds over
them (``lfjax.drivers.sharding.split_cpu``); ``auto`` (the default) gives the
most seeds of the runs to do, 1 keeps one device. Interrupt it at any time
(Ctrl-C, kill -TERM, or a crash): finished runs are never redone, an
interrupted run resumes from its last full-state checkpoint (bit-exact, see
lfjax.run). ``time_limit`` (seconds, or 90s / 45m / 2h) ends the command so
after that much wall time, as kill -TERM would: the running run checkpoints at
the end of its current chunk (a run on a host env that cannot resume, such as
LunarLander's, starts over next time).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from experiments import report
from experiments.definitions import BUDGETS, EXPERIMENTS, RunSpec, run_dir, run_overrides, runs_of
from lfjax.config import ConfigError, make_config, parse_duration, wants_help  # no jax: lfjax.config imports no backend

DEFAULT_ROOT = Path(__file__).resolve().parent / "results"
# what may differ between the saved config.json of a run and a re-run of it
# (layer_update and devices change how fast a run goes, not what it computes; eval_every
# adds evals.csv and changes no training number: a shared run done without it stands;
# checkpoint_every only says when the state is saved, and a resumed run is exact)
_VOLATILE = {"out", "overwrite", "resume", "progress", "layer_update", "devices", "eval_every", "checkpoint_every"}
_LAYOUT = ("layer_update", "devices")


class ExperimentError(ValueError):
    """Bad arguments or a run directory that belongs to another config; one line."""


def _comparable(d: dict) -> dict:
    return {k: v for k, v in json.loads(json.dumps(d)).items() if k not in _VOLATILE}


def _saved_config(path: Path) -> dict:
    saved = json.loads(path.read_text())
    try:
        return make_config(saved).to_dict()
    except ConfigError:
        return saved  # unreadable as a config: certainly not this one


def run_status(out: Path) -> str:
    """``done`` (summary.json), ``diverged`` (diverged.json: rerunning would diverge
    again, the same seeds being the same numbers), ``partial`` (a state checkpoint
    to resume), or ``new``."""
    if (out / "summary.json").is_file():
        return "done"
    if (out / "diverged.json").is_file():
        return "diverged"
    if (out / "checkpoint" / "state.msgpack").is_file():
        return "partial"
    return "new"


def _record_sitting(out: Path, started: float, from_step: int | None, finished: bool) -> None:
    """``from_step``: where the sitting resumed (lfjax.run's summary); None if it did not finish."""
    from lfjax.io.store import atomic_write_text

    path = out / "sittings.json"
    sittings = json.loads(path.read_text()) if path.is_file() else []
    sittings.append(dict(started=started, seconds=time.time() - started, from_step=from_step, finished=finished))
    atomic_write_text(path, json.dumps(sittings, indent=2))


def split_cpu_for(choice: str, specs: list[RunSpec]) -> int:
    """:func:`split_cpu` for the runs ``specs``, counted without starting the backend."""
    return split_cpu(choice, [make_config(run_overrides(s, single_width=False)) for s in specs])


def split_cpu(choice: str, cfgs: list) -> int:
    """``cpu_devices`` (``auto``: the most runs of any of ``cfgs``, where the backend has not
    started yet, as in a process of its own) -> devices now visible."""
    from lfjax.drivers import sharding
    from lfjax.hyper import num_runs

    if choice == "auto":
        n = max((num_runs(c) for c in cfgs), default=1)
    elif choice.isdigit() and int(choice) >= 1:
        n = int(choice)
    else:
        raise ExperimentError(f"cpu_devices={choice!r}; accepted: auto or a positive count")
    return sharding.split_cpu(n, strict=choice != "auto")


def on_devices(cfg, visible: int):
    """``cfg`` with its runs sharded over as many of ``visible`` devices as they fill evenly."""
    from lfjax.drivers.sharding import devices_for
    from lfjax.hyper import num_runs

    return make_config(dict(cfg.to_dict(), devices=devices_for(num_runs(cfg), visible)))


def run_one(spec: RunSpec, root: Path, progress: bool = True, devices: int = 1) -> dict:
    """Train one (game, variant) unless already done; resume if interrupted before.
    ``devices``: those visible, over which its runs are sharded (as many as fill them evenly)."""
    from lfjax import run as lfrun
    from lfjax.env_names import is_gymnasium
    from lfjax.host_env import why_not_resumable
    from lfjax.io.store import atomic_write_text

    out = run_dir(root, spec)
    cfg = on_devices(make_config(run_overrides(spec), out=str(out), overwrite=True, progress=progress), devices)
    status = run_status(out)
    saved = out / "config.json"
    # through make_config, so that keys added to Config since the run started take their defaults
    if status != "new" and saved.is_file() and _comparable(_saved_config(saved)) != _comparable(cfg.to_dict()):
        raise ExperimentError(
            f"{out} holds a run of another config (the experiment definition changed); "
            "move it away or pass another root=DIR"
        )
    if status == "done":
        print(f"experiments: {spec.name} ({spec.budget}) done, skipped", flush=True)
        return json.loads((out / "summary.json").read_text())
    if status == "diverged":
        msg = json.loads((out / "diverged.json").read_text())["message"]
        print(f"experiments: {spec.name} ({spec.budget}) diverged before ({msg}), skipped", flush=True)
        return {}
    out.mkdir(parents=True, exist_ok=True)
    resume = status == "partial"
    why = why_not_resumable(out / "checkpoint") if resume and is_gymnasium(cfg.env) else None
    if why:  # LunarLander's Box2D envs: the sitting that stopped is lost, the run starts over
        print(
            f"experiments: {spec.name} ({spec.budget}) cannot resume (its host envs {why}); starting over", flush=True
        )
        (out / "checkpoint" / "state.msgpack").unlink()
        resume = False
    if resume:
        # a checkpoint's state is laid out by these (layer_update=fused keeps the
        # optimiser state per cell), so a run resumes with the ones it started with
        kept = {k: v for k, v in json.loads(saved.read_text()).items() if k in _LAYOUT}
        cfg = make_config(dict(cfg.to_dict(), **kept))
    if not resume:  # a run that died before its first checkpoint starts over
        for f in ("metrics.csv", "sittings.json"):
            (out / f).unlink(missing_ok=True)
    print(f"experiments: {spec.name} ({spec.budget}) {'resuming' if resume else 'starting'}", flush=True)
    started = time.time()
    try:
        summary = lfrun.run(cfg, out, resume=resume)
    except lfrun.Diverged as e:
        _record_sitting(out, started, None, finished=False)
        atomic_write_text(out / "diverged.json", json.dumps(dict(message=str(e)), indent=2))
        # metrics.csv shows how it went; the replay-holding state has no further use
        (out / "checkpoint" / "state.msgpack").unlink(missing_ok=True)
        raise
    except BaseException:
        _record_sitting(out, started, None, finished=False)
        raise
    _record_sitting(out, started, summary["resumed_from_step"], finished=True)
    if not _measured_staleness(out, cfg):
        return summary  # its state stays, for python -m experiments.staleness
    # the replay-holding state is only for resuming; a finished run keeps its params
    (out / "checkpoint" / "state.msgpack").unlink(missing_ok=True)
    return summary


def _measured_staleness(out: Path, cfg) -> bool:
    """A finished context=stored replay run's stored contexts against its current
    network's, while its replay is still there (``staleness.json``); False if that failed."""
    from experiments import staleness

    if staleness.why_not_measurable(cfg) is not None:
        return True
    try:
        staleness.measure(out)
    except Exception as e:  # the run is done either way: say so, and keep what measuring needs
        print(
            f"experiments: {out.name}: staleness not measured ({type(e).__name__}: {e}); "
            f"its checkpoint/state.msgpack is kept for python -m experiments.staleness {out}",
            flush=True,
        )
        return False
    return True


def parse_args(argv: list[str]) -> dict:
    if not argv or argv[0] not in EXPERIMENTS:
        raise ExperimentError(f"first argument: an experiment, one of {', '.join(EXPERIMENTS)}")
    args = dict(
        name=argv[0],
        budget="cpu",
        games=None,
        agents=None,
        root=str(DEFAULT_ROOT),
        progress=True,
        cpu_devices="auto",
        time_limit=None,
    )
    keys = ", ".join(k for k in args if k != "name")
    for a in argv[1:]:
        if "=" not in a:
            raise ExperimentError(f"argument {a!r} is not key=value (keys: {keys})")
        k, v = a.split("=", 1)
        if k not in args or k == "name":
            raise ExperimentError(f"unknown key {k!r}; accepted: {keys}")
        args[k] = v
    if args["budget"] not in BUDGETS:
        raise ExperimentError(f"budget={args['budget']!r}; accepted: {', '.join(BUDGETS)}")
    for k in ("games", "agents"):
        if args[k] is not None:
            args[k] = tuple(s.strip() for s in args[k].split(",") if s.strip())
    if isinstance(args["progress"], str):
        args["progress"] = args["progress"].lower() in ("1", "true", "yes", "on")
    if args["time_limit"] is not None:
        args["time_limit"] = parse_duration("time_limit", args["time_limit"])
    return args


def argv_value(argv: list[str], key: str) -> str:
    """``key``'s value as the command line spelled it."""
    return next(a.split("=", 1)[1] for a in argv if a.startswith(f"{key}="))


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if wants_help(argv):
        print(f"{__doc__}\nNAME: one of {', '.join(EXPERIMENTS)}")
        return 0
    try:
        args = parse_args(argv)
        specs = runs_of(args["name"], args["budget"], args["games"], args["agents"])
        todo = [s for s in specs if run_status(run_dir(Path(args["root"]), s)) in ("new", "partial")]
        devices = split_cpu_for(args["cpu_devices"], todo)
    except (ExperimentError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    # only now: lfjax.run imports gymnax, which starts the XLA backend (no more splitting)
    from lfjax.drivers.threefry import unroll_threefry_on_cpu
    from lfjax.run import Diverged, graceful_stop_signals, stop_after

    unroll_threefry_on_cpu()  # as python -m lfjax.train runs: the same numbers, fewer ops

    graceful_stop_signals()  # end a sitting with kill -TERM: the running run checkpoints
    timed_out = stop_after(args["time_limit"]) if args["time_limit"] else None
    root = Path(args["root"])
    rc = 0
    try:
        for i, spec in enumerate(specs):
            print(f"experiments: [{i + 1}/{len(specs)}] {args['name']} {spec.name}", flush=True)
            try:
                run_one(spec, root, progress=args["progress"], devices=devices)
            except Diverged as e:  # one diverged run does not stop the sweep; RESULTS.md lists it
                print(f"experiments: {spec.name} diverged: {e}", file=sys.stderr, flush=True)
                rc = 3
    except KeyboardInterrupt:
        timed = timed_out is not None and timed_out.is_set()
        why = f"time_limit={argv_value(argv, 'time_limit')} reached" if timed else "interrupted"
        print(f"experiments: {why}; rerun the same command to continue", file=sys.stderr)
        rc = 130
    except (ExperimentError, ConfigError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    report.write_report(root)
    return rc


if __name__ == "__main__":
    sys.exit(main())
