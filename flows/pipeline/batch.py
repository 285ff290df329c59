"""`matlens batch`: many sessions x flows, each pair exactly a `matlens run`, locally or on Ray.

Every (session, flow) pair is `run_flow(session, flow, run=<flow name>)`, so a batch writes
what `matlens run` writes (sidecars, keys, provenance, report.json) and shares its cache. The
pairs of one session whose flows share a stage (same name, class, version, parameters) run one
after another, so the second finds the first's sidecar finished and reuses it; every other pair
runs at once. Pairs on one session never write the same folder (a run's lock refuses a second
writer), and a sidecar is only reused from a finished run, so concurrent pairs are safe.

On Ray each pair is one task (retried by Ray when its worker dies), and a stateless stage of
a session longer than `RANGE_FRAMES` frames runs as range tasks that read the log files
themselves: on a cluster the sessions must lie on a path every node sees. Ray is imported
only here, and only when asked for: `pip install matlens[ray]`.
"""

from __future__ import annotations

import glob
import logging
import os
import time
from collections import deque
from pathlib import Path

from matlens.schemas.errors import MatlensError

from matlens.flows.errors import FlowError
from matlens.flows.log.session import SESSION_FILE, Session
from matlens.flows.log.summary import channel_counts
from matlens.flows.pipeline.flowdef import Flow, load_flow
from matlens.flows.pipeline.runner import Split, run_flow
from matlens.flows.progress import Progress

# Frames per range task of a stateless stage (bench/batch.py measures the cost of a range
# against its frames: ~0.1 s of set-up-free overhead per task, against 0.1-0.4 s per frame of
# detect or material on real frames, so 64 frames keep the overhead near 1 % while a
# 10-minute session at 30 fps still gives ~280 tasks to spread over a cluster).
RANGE_FRAMES = 64
RETRIES = 3  # Ray's max_retries for a pair or range task whose worker died


def expand_sessions(args: list[str]) -> list[Path]:
    """Session folders from folders and globs, each once, in the order given."""
    out: list[Path] = []
    seen = set()
    for arg in args:
        if glob.has_magic(arg):
            hits = sorted(Path(p) for p in glob.glob(arg) if (Path(p) / SESSION_FILE).is_file())
            if not hits:
                raise FlowError(f"{arg} matches no session folder (a folder holding {SESSION_FILE}); check the pattern.")
        else:
            hits = [Path(arg)]  # a missing or broken one fails as its own pairs, the rest go on
        for p in hits:
            key = os.path.realpath(p)
            if key not in seen:
                seen.add(key)
                out.append(Path(key))
    if not out:
        raise FlowError("no sessions given; name session folders or a glob such as 'recordings/*'.")
    return out


def _signatures(flow: Flow) -> set[str]:
    """Each stage as what its cache key is made of, short of the session: name, class, version,
    parameters and, recursively, the stages its inputs come from (files by path)."""
    producer = {t: spec for spec in flow.stages for t in spec.stage.outputs()}
    memo: dict[str, str] = {}

    def sig(spec, seen=()) -> str:
        if spec.name not in memo:
            ups = sorted((i.topic, sig(producer[i.topic], seen + (spec.name,)) if i.topic in producer
                          and producer[i.topic] is not spec and producer[i.topic].name not in seen else "session")
                         for i in spec.stage.inputs())
            memo[spec.name] = repr((spec.name, spec.uses, spec.stage.version, sorted(spec.params.items()), ups))
        return memo[spec.name]
    return {sig(spec) for spec in flow.stages}


def _shares(a: Flow, b: Flow) -> bool:
    """Whether two flows have a stage in common, which one of them should compute for both."""
    return bool(_signatures(a) & _signatures(b))


def chains(flows: list[Flow]) -> list[list[int]]:
    """Flow indices grouped so that flows sharing a stage (also through a third) run in order."""
    group = list(range(len(flows)))
    for i in range(len(flows)):
        for j in range(i):
            if _shares(flows[i], flows[j]):
                old, new = group[i], group[j]
                group = [new if g == old else g for g in group]
    return [[i for i in range(len(flows)) if group[i] == g] for g in sorted(set(group))]


def run_pair(session: str, flow_ref: str, overrides: list[str], force: bool = False,
             split: Split | None = None) -> dict:
    """One pair, as `matlens run SESSION --flow F --set ...` would run it; a user error is a row."""
    started = time.time()
    row = {"session": session, "flow": flow_ref, "run": None, "status": "ok", "stages": {}, "frames": 0,
           "seconds": 0.0, "error": None}
    try:
        flow = load_flow(flow_ref, overrides)
        row["run"] = flow.name
        report = run_flow(Session.open(session), flow, flow.name, force=force, quiet=True, split=split)
        row["stages"] = {name: st["status"] for name, st in report["stages"].items()}
        row["frames"] = max((int(st.get("frames") or 0) for st in report["stages"].values()), default=0)
    except MatlensError as exc:
        row.update(status="error", error=str(exc))
    row["seconds"] = round(time.time() - started, 3)
    return row


def session_frames(session: Path) -> int:
    """The frames of a session (its most frequent channel), for the progress line; 0 if unreadable."""
    try:
        return max((channel_counts(session / SESSION_FILE) or {}).values(), default=0)
    except (MatlensError, OSError):
        return 0


def run_batch(sessions: list[str], flows: list[str], overrides: list[str] = (), ray_address: str | None = None,
              workers: int | None = None, force: bool = False, range_frames: int | None = None) -> dict:
    """Every pair of `sessions` x `flows`; without `ray_address` one after another in this
    process, else on Ray ("local": a Ray started here with `workers` CPUs, or the running one)."""
    paths = expand_sessions(list(sessions))
    flow_refs = list(flows) or ["default"]
    loaded = [load_flow(f, list(overrides)) for f in flow_refs]  # a bad flow fails before any work
    names = {}
    for ref, flow in zip(flow_refs, loaded):
        if flow.name in names:
            raise FlowError(f"flows {names[flow.name]} and {ref} are both named {flow.name!r} and would write the same "
                            "run folder; give one of them another `flow = \"...\"` name.")
        names[flow.name] = ref
    groups = chains(loaded)
    pairs = [(s, f) for s in range(len(paths)) for f in range(len(flow_refs))]
    frames = {s: session_frames(p) for s, p in enumerate(paths)}
    progress = Progress("batch", len(pairs), unit="pairs")
    rows: dict[tuple, dict] = {}
    counted = {"frames": 0, "failed": 0}
    started = time.time()

    def done(key: tuple, row: dict) -> None:
        rows[key] = row
        counted["frames"] += frames[key[0]]
        counted["failed"] += row["status"] != "ok"
        total = sum(frames.values()) * len(flow_refs)
        progress.update(note=f"{counted['frames']}/{total} frames" +
                        (f"  {counted['failed']} failed" if counted["failed"] else ""))

    def args_of(key: tuple) -> tuple:
        return str(paths[key[0]]), _abs_flow(flow_refs[key[1]]), list(overrides), force

    if ray_address is None:
        for key in pairs:
            done(key, _guarded(run_pair, *args_of(key)))
        where = "local, one pair after another"
    else:
        where = _run_on_ray(ray_address, workers, range_frames or RANGE_FRAMES, paths, groups, args_of, done)
    progress.close()
    ordered = [rows[k] for k in pairs]
    return {"pairs": ordered, "where": where, "seconds": round(time.time() - started, 3),
            "ok": sum(r["status"] == "ok" for r in ordered), "failed": sum(r["status"] != "ok" for r in ordered)}


def _abs_flow(ref: str) -> str:
    """A flow file as an absolute path (a task may run in another folder); a shipped name as is."""
    return str(Path(ref).resolve()) if ref.endswith(".toml") and Path(ref).is_file() else ref


def _guarded(fn, *args) -> dict:
    """A pair whose code failed unexpectedly is a row too: the batch goes on (the error names it)."""
    try:
        return fn(*args)
    except Exception as exc:  # not a user error: a bug or an OS failure, reported, never hidden
        return {"session": args[0], "flow": args[1], "run": None, "status": "failed", "stages": {}, "frames": 0,
                "seconds": 0.0, "error": f"{type(exc).__name__}: {exc}"}


# ---- Ray ------------------------------------------------------------------------------------

def _import_ray():
    try:
        import ray
    except ImportError:
        raise FlowError("--ray needs Ray, which is not installed; `pip install 'matlens[ray]'` installs it "
                        "(or leave out --ray to run the batch here, one pair after another).") from None
    return ray


def connect(address: str, workers: int | None = None):
    """Ray, started here (`local`) unless one already is, or joined at a cluster address."""
    ray = _import_ray()
    if ray.is_initialized():
        return ray
    quiet = dict(include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING)
    try:
        if address == "local":
            # Ray runs its workers at nice 15; here they get the priority `matlens run` has (measured on
            # a shared 2-core machine: niced workers were starved, 2 workers 0.85x the speed of 1)
            os.environ.setdefault("RAY_worker_niceness", "0")
            ray.init(num_cpus=workers or os.cpu_count(), **quiet)
        else:
            ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise FlowError(f"cannot reach a Ray cluster at {address} ({str(exc).splitlines()[0] if str(exc) else exc}); "
                        "give the head node's address (host:6379 or ray://host:10001) or `--ray local`.") from None
    return ray


def _run_on_ray(address: str, workers: int | None, range_frames: int, paths: list[Path], groups: list[list[int]],
                args_of, done) -> str:
    ray = connect(address, workers)
    pair_task = ray.remote(max_retries=RETRIES)(_ray_pair)
    queue = {(s, g): deque(chain) for s in range(len(paths)) for g, chain in enumerate(groups)}
    pending = {}

    def submit(chain_key):
        if queue[chain_key]:
            key = (chain_key[0], queue[chain_key].popleft())
            pending[pair_task.remote(*args_of(key), range_frames)] = (key, chain_key)

    for chain_key in queue:
        submit(chain_key)
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        key, chain_key = pending.pop(ready[0])
        try:
            row = ray.get(ready[0])
        except Exception as exc:  # the worker died more often than RETRIES, or the task could not run
            session, flow = args_of(key)[:2]
            row = {"session": session, "flow": flow, "run": None, "status": "failed", "stages": {}, "frames": 0,
                   "seconds": 0.0, "error": f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"}
        done(key, row)
        submit(chain_key)
    cpus = int(ray.cluster_resources().get("CPU", 0))
    return f"Ray ({address}, {cpus} CPUs)"


def _ray_pair(session: str, flow_ref: str, overrides: list[str], force: bool, range_frames: int) -> dict:
    """A pair as a Ray task; its long stateless stages go out as range tasks."""
    import ray

    window = max(2, 2 * int(ray.cluster_resources().get("CPU", 1)))

    def ordered(fn, items):
        """fn(item) as Ray tasks, at most `window` in flight, results in the order of the items."""
        range_task = ray.remote(max_retries=RETRIES)(fn)
        pending = deque()
        for item in items:
            pending.append(range_task.remote(item))
            if len(pending) >= window:
                yield ray.get(pending.popleft())
        while pending:
            yield ray.get(pending.popleft())

    return _guarded(run_pair, session, flow_ref, overrides, force, Split(range_frames, ordered))
