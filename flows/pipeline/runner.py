"""`matlens run`: execute a flow over a session, one sidecar per stage, nothing recomputed twice.

Planning happens before any work: every stage's inputs must come from the session or from a
stage earlier in the flow, and stages are ordered by those edges. Each stage has a key (name,
class, version, parameters and the keys of its inputs); a finished sidecar anywhere in the
session with the same key is reused (linked into the run), otherwise the stage runs: its
inputs are read from the session and the upstream sidecars as one log, joined per frame,
and its outputs plus a per-frame timing channel go into `<stage>.mcap` (written as `.partial`
and renamed when whole, so an interrupted run leaves nothing that looks complete).

External sidecars (`matlens import-trajectory`, provenance `"external": true`) in the target
run's folder are part of that run's log: their topics are sources when planning (after the
flow's own outputs and the session), and their provenance key stands for them in the keys of
the stages that read them, so importing another trajectory reruns exactly those stages.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from matlens.schemas import REGISTRY, TOPICS, messages
from matlens.schemas.topics import image_topic, timing_topic
from matlens.stages.base import Frame, Input, Stage, StageError, stage_class

from matlens.flows.errors import FlowError
from matlens.flows.pipeline.flowdef import Flow, StageSpec
from matlens.flows.log.reader import LogReader, chunk_problem
from matlens.flows.log.writer import LogWriter
from matlens.flows.log.summary import channel_counts, read_provenance
from matlens.flows.pipeline import onepass
from matlens.flows.pipeline.derived import DiskDerived
from matlens.flows.pipeline.parallel import ordered_map
from matlens.flows.progress import Progress, note, side_by_side
from matlens.flows.log.session import (REPORT, Session, code_version, content_digest, file_digest, locked,
                                      run_problem, seal_run, shipped_file, write_atomic)

TIMING_TYPE = "matlens_msgs/msg/StageTiming"
BATCH = 8  # frames per task for parallel workers


@dataclass
class Planned:
    spec: StageSpec
    providers: dict[str, str]        # input topic -> "session" or the providing stage's name
    files: dict[str, str] = field(default_factory=dict)  # file parameter -> digest
    key: str = ""
    status: str = ""                 # "run" or "reused"
    report: dict = field(default_factory=dict)


@dataclass
class Split:
    """How `matlens batch` runs a long stateless stage: ranges of `frames` frames, each
    `process_range(item)`, mapped by `map(fn, items)` in order (Ray tasks)."""
    frames: int
    map: object  # Callable[[Callable, Iterable], Iterator]: results in the order of the items


# ---- planning ---------------------------------------------------------------------------

def plan(flow: Flow, session_topics: set[str], external: dict[str, str] | None = None) -> list[Planned]:
    """Order the stages by their inputs; fail with one sentence if an input has no source.

    `external` maps the topics of the run's external sidecars to the sidecar's name: they are
    sources like the session, after the flow's own stages."""
    external = external or {}
    produced: dict[str, str] = {}
    for spec in flow.stages:
        for topic in list(spec.stage.outputs()) + [timing_topic(spec.name)]:
            if topic in produced:
                raise FlowError(f"stages {produced[topic]} and {spec.name} of flow {flow.name} both write {topic}.")
            produced[topic] = spec.name
    nodes: dict[str, Planned] = {}
    for spec in flow.stages:
        providers = {}
        for inp in spec.stage.inputs():
            if inp.topic in produced and produced[inp.topic] != spec.name:
                providers[inp.topic] = produced[inp.topic]
            elif image_topic(inp.topic, session_topics) in session_topics:
                providers[inp.topic] = "session"  # raw or in a compressed image transport
            elif inp.topic in external:
                providers[inp.topic] = external[inp.topic]
            elif inp.required:
                raise FlowError(f"stage {spec.name} needs {inp.topic}, which neither the session nor any stage of "
                                f"flow {flow.name} provides ({_who_writes(inp.topic)}).")
        nodes[spec.name] = Planned(spec, providers)
    clash = set(nodes) & set(external.values())
    if clash:
        raise FlowError(f"flow {flow.name} has a stage named {', '.join(sorted(clash))}, like an external sidecar of "
                        "the run; rename the stage or use another run.")
    ordered: list[Planned] = []
    done: set[str] = set(external.values())
    while len(ordered) < len(nodes):
        ready = [n for n in nodes.values() if n.spec.name not in done
                 and all(p == "session" or p in done for p in n.providers.values())]
        if not ready:
            stuck = ", ".join(n for n in nodes if n not in done)
            raise FlowError(f"the stages {stuck} of flow {flow.name} depend on each other in a cycle.")
        ordered.append(ready[0])
        done.add(ready[0].spec.name)
    return ordered


def external_sidecars(run_dir: Path) -> dict[str, dict]:
    """The sidecars of a run that no stage wrote (`matlens import-trajectory`): name -> key, topics, counts."""
    found = {}
    for path in sorted(run_dir.glob("*.mcap")) if run_dir.is_dir() else []:
        prov = read_provenance(path)
        if not prov or prov.get("external") is not True:
            continue
        counts = channel_counts(path) or {}
        found[path.stem] = {"key": prov.get("key") or file_digest(path), "topics": counts, "path": path}
    return found


def _who_writes(topic: str) -> str:
    for t in TOPICS:
        if t.name == topic:
            return f"it is written by {t.writer}"
    return "no part of matlens writes it; check the topic name"


def file_path(value: str) -> Path:
    """A file parameter's path: as given, or, when relative and absent from the cwd, a file
    shipped with matlens (`models/material.npz`), found from anywhere, installed or not."""
    path = Path(value).expanduser()
    if not path.is_absolute() and not path.exists() and shipped_file(path).is_file():
        return shipped_file(path)
    return path


def file_digests(spec: StageSpec) -> dict[str, str]:
    """Digests of the files a stage's parameters name (models), checked before any work."""
    out = {}
    for name in spec.stage.file_params():
        path = file_path(spec.stage.config[name])
        if path.is_dir():
            raise FlowError(f"{spec.name}.{name}: {path} is a directory; give the path of the file.")
        if not path.is_file():
            raise FlowError(f"{spec.name}.{name}: {path} does not exist; give the path of the file.")
        out[name] = file_digest(path)
    return out


def load_files(stage: Stage) -> None:
    """Read the files named by a stage's parameters: stages get bytes, never paths to open."""
    for name in stage.file_params():
        stage.files[name] = file_path(stage.config[name]).read_bytes()


def stage_key(node: Planned, keys: dict[str, str]) -> str:
    spec = node.spec
    blob = json.dumps({"name": spec.name, "uses": spec.uses, "version": spec.stage.version, "params": spec.params,
                       "files": node.files, "inputs": {t: keys[p] for t, p in sorted(node.providers.items())}},
                      sort_keys=True)
    return "stage:" + hashlib.blake2b(blob.encode(), digest_size=16).hexdigest()


def session_key(session: Session) -> str:
    """The content digest of session.mcap (its summary section and chunk CRCs): cheap, and it
    changes with the content, unlike size and modification time."""
    return content_digest(session.mcap)


def _find_cached(session: Session, name: str, key: str, prefer: Path) -> Path | None:
    candidates = [prefer] + sorted(session.runs_dir.glob(f"*/{name}.mcap"))
    for path in candidates:
        if path.is_file():
            if path != prefer and run_problem(session, path.parent.name):
                continue  # another run's sidecar counts only when that run is finished
            prov = read_provenance(path)
            if prov and prov.get("key") == key and not chunk_problem(path):
                return path  # a damaged sidecar is never a cache hit: the stage runs again
    return None


# ---- running ----------------------------------------------------------------------------

def run_flow(session: Session, flow: Flow, run: str, force: bool = False, workers: int = 1,
             quiet: bool = False, split: Split | None = None, one_pass: bool = True) -> dict:
    """Run `flow` over `session` into runs/<run>/; `split` (from `matlens batch`) runs each
    stateless stage over frame ranges on other workers instead of in this process.

    `one_pass` runs the stages that can go together in one pass over the log (`passes`);
    without it each stage reads the log itself, one after another (same sidecars)."""
    if not run or "/" in run or run.startswith("."):
        raise FlowError(f"run name {run!r} must be a plain folder name.")
    if not 1 <= workers <= 64:
        raise FlowError(f"--workers must be within [1, 64], not {workers}.")
    topic_counts = channel_counts(session.mcap)
    if topic_counts is None:
        raise FlowError(f"{session.mcap} has no summary (was its recorder killed?); "
                        "`matlens repair` writes a valid copy to run on.")
    run_dir = session.run_dir(run)
    external = external_sidecars(run_dir)
    for node in plan(flow, set(topic_counts), {t: name for name, x in external.items() for t in x["topics"]}):
        file_digests(node.spec)  # a bad flow fails here, before the run folder is touched
    # One BLAS thread: the stages' matrix products are small (3 x 3 covariances, N x 6 normal
    # equations), and a second BLAS thread spinning beside the pass's own threads cost the demo's
    # pass 7 s of its 35 s of CPU (20.2 -> 18.4 s of wall time on two cores).
    with locked(run_dir, f"run {run} of session {session.name}"), threadpool_limits(limits=1, user_api="blas"):
        # Not finished from here on: a run killed below never leaves an old report beside new sidecars.
        (run_dir / REPORT).unlink(missing_ok=True)
        for stale in run_dir.glob("*.mcap.partial"):
            stale.unlink()  # a killed run's half sidecar: derived data, recomputed
        return _run_locked(session, flow, run, run_dir, topic_counts, force, workers, quiet, split, one_pass)


def _run_locked(session: Session, flow: Flow, run: str, run_dir: Path, topic_counts: dict, force: bool,
                workers: int, quiet: bool, split: Split | None = None, one_pass: bool = True) -> dict:
    external = external_sidecars(run_dir)
    nodes = plan(flow, set(topic_counts), {t: name for name, x in external.items() for t in x["topics"]})
    keys = {"session": session_key(session), **{name: x["key"] for name, x in external.items()}}
    for node in nodes:
        node.files = file_digests(node.spec)
        node.key = keys[node.spec.name] = stage_key(node, keys)
    for leftover in run_dir.glob("*.mcap"):
        if leftover.stem not in keys:
            leftover.unlink()  # a sidecar of a stage this flow no longer has
    write_atomic(run_dir / "flow.toml", flow.to_toml({"code_version": code_version(), "session": session.name}))
    started = time.time()
    frames_of: dict[str, int] = {name: max(x["topics"].values(), default=0) for name, x in external.items()}
    to_run, making = [], set()
    for node in nodes:
        name = node.spec.name
        target = run_dir / f"{name}.mcap"
        # a stage whose input is made again here reads the new input: keys are configurations, and
        # slam is not bitwise repeatable, so another run's map of the same key came from other poses
        remade = any(provider in making for provider in node.providers.values())
        cached = None if force or remade else _find_cached(session, name, node.key, target)
        if cached is None:
            node.status = "run"
            to_run.append(node)
            making.add(name)
            continue
        if cached != target:
            _link(cached, target)
        node.status = "reused"
        prov = read_provenance(target) or {}
        node.report = {"status": "reused", "from": str(cached.relative_to(session.root)),
                       "frames": prov.get("frames", 0), "seconds": 0.0, "original_seconds": prov.get("seconds"),
                       "warnings": prov.get("warnings", [])}
        frames_of[name] = int(node.report.get("frames") or 0)
        if not quiet:
            note(f"{name}: reused {cached.relative_to(session.root)}")
    for group in passes(to_run, together=one_pass and split is None):
        _run_pass(group, session, run_dir, keys, topic_counts, frames_of, workers, quiet, split)
        for node in group:
            frames_of[node.spec.name] = int(node.report.get("frames") or 0)
    report = {"session": session.name, "run": run, "flow": flow.name, "code_version": code_version(),
              "started": _iso(started), "finished": _iso(time.time()), "seconds": round(time.time() - started, 3),
              "stages": {n.spec.name: {"key": n.key, **n.report} for n in nodes},
              "external": {name: {"key": x["key"], "topics": sorted(x["topics"])} for name, x in external.items()}}
    return seal_run(session, run, report)  # last: the run is finished


def passes(nodes: list[Planned], together: bool = True) -> list[list[Planned]]:
    """The stages to run, grouped into passes over the log, in order.

    A stage joins the pass of the stages it reads, unless it reads a topic one of them writes
    only when finished (`Stage.final_topics`, e.g. SLAM's optimised trajectory): it then runs
    in the next pass, reading that stage's finished sidecar from disk."""
    if not together:
        return [[n] for n in nodes]
    by_name = {n.spec.name: n for n in nodes}
    level: dict[str, int] = {}
    for node in nodes:
        lv = 0
        for topic, provider in node.providers.items():
            if provider in level:
                final = topic in by_name[provider].spec.stage.final_topics()
                lv = max(lv, level[provider] + int(final))
        level[node.spec.name] = lv
    return [[n for n in nodes if level[n.spec.name] == k] for k in range(max(level.values(), default=-1) + 1)]


def _run_pass(group: list[Planned], session: Session, run_dir: Path, keys: dict, topic_counts: dict,
              frames_of: dict, workers: int, quiet: bool, split: Split | None) -> None:
    """Run the stages of one pass: alone as before, or together on threads (`onepass`)."""
    names = {n.spec.name for n in group}
    totals = dict(frames_of)
    read_as = {n.spec.name: read_topics(n.spec.stage.inputs(), n.providers, topic_counts) for n in group}
    for node in group:
        totals[node.spec.name] = _total(node, topic_counts, totals, read_as[node.spec.name])

    def on_disk(node):
        return sorted({run_dir / f"{p}.mcap" for p in node.providers.values() if p != "session" and p not in names})

    if len(group) == 1:
        node = group[0]
        node.report = _run_stage(node, [session.mcap] + on_disk(node), run_dir / f"{node.spec.name}.mcap", keys,
                                 totals[node.spec.name], workers, quiet, split, read_as[node.spec.name])
        return
    abort = threading.Event()
    window = 16 + sum(_lag(n.spec.stage, workers) for n in group)
    disk_readers: dict[str, list[onepass.Feed]] = defaultdict(list)
    stage_readers: dict[str, dict[str, list[onepass.Feed]]] = {name: defaultdict(list) for name in names}
    feeds = {}
    for node in group:
        name = node.spec.name
        declared = [i.topic for i in node.spec.stage.inputs() if i.topic in node.providers]
        upstream = {node.providers[t] for t in declared if node.providers[t] in names}
        disk = [t for t in declared if node.providers[t] not in names]
        feeds[name] = feed = onepass.Feed(name, {onepass.DISK} | upstream, abort, window * (len(disk) + 1))
        for t in declared:
            if node.providers[t] in names:
                stage_readers[node.providers[t]][t].append(feed)
            else:
                disk_readers[read_as[name].get(t, t)].append(feed)
    files = [session.mcap] + sorted({p for n in group for p in on_disk(n)})
    # Set up here, one stage after another, before any thread runs: a setup may import a large
    # package (the material stage imports torch to export its graph on a first run) while
    # another stage's thread calls scipy, which reads the half-imported module from sys.modules
    # and raises (scipy's array_api_compat: "partially initialized module 'torch'").
    for node in group:
        if not (node.spec.stage.stateless and workers > 1):  # those set up in their worker processes
            _setup(node.spec.stage)
    jobs = {"log reader": lambda: onepass.hub(LogReader(files).messages(list(disk_readers)), disk_readers,
                                              list(feeds.values()), abort)}
    for node in group:
        name = node.spec.name
        outlet = onepass.Outlet(name, stage_readers[name], feeds[name])
        jobs[name] = (lambda node=node, outlet=outlet: _run_stage(
            node, [], run_dir / f"{node.spec.name}.mcap", keys, totals[node.spec.name], workers, quiet,
            read_as=read_as[node.spec.name], feed=feeds[node.spec.name], outlet=outlet, set_up=True))
    with side_by_side():
        reports = onepass.run_threads(jobs, abort, list(feeds.values()))
    for node in group:
        node.report = reports[node.spec.name]


def _total(node: Planned, topic_counts: dict, totals: dict, read_as: dict[str, str]) -> int | None:
    """Frames the stage will see, for its progress line: its trigger's messages (or upstream frames)."""
    declared = node.spec.stage.inputs()
    trigger = next((i for i in declared if i.trigger), next(i for i in declared if not i.latched))
    provider = node.providers.get(trigger.topic)
    return topic_counts.get(read_as.get(trigger.topic, trigger.topic)) if provider == "session" \
        else totals.get(provider or "")


def _lag(stage: Stage, workers: int) -> int:
    """Frames a stage may hold before answering: its batch, or its worker processes' queue."""
    batch = max(1, int(stage.config.get("batch", 1)))
    if stage.stateless and workers > 1:
        return (3 * workers + 1) * max(BATCH, batch) + 1
    return batch + 1


def _run_stage(node: Planned, inputs: list[Path], target: Path, keys: dict, total: int | None,
               workers: int, quiet: bool, split: Split | None = None, read_as: dict[str, str] | None = None,
               feed: onepass.Feed | None = None, outlet: onepass.Outlet | None = None, set_up: bool = False) -> dict:
    """One stage over its frames: read from `inputs`, or, in a pass, from `feed`, answering
    the stages of the pass that read it through `outlet` (`set_up`: its setup already ran, in
    the pass's thread)."""
    spec, stage = node.spec, node.spec.stage
    declared = stage.inputs()
    trigger = next((i for i in declared if i.trigger), next(i for i in declared if not i.latched))
    progress = None if quiet else Progress(spec.name, total)
    outputs = stage.outputs()
    started = time.time()
    latencies: list[float] = []
    writer = LogWriter(target)
    try:
        source = feed.messages() if feed is not None else LogReader(inputs).messages(list(_as_declared(declared, read_as)))
        frames = _frames(source, declared, trigger, stage, read_as=read_as)
        if outlet is not None:
            frames = outlet.track(frames)
        batch = max(1, int(stage.config.get("batch", 1)))
        ranged = stage.stateless and split is not None and (total or 0) > split.frames
        if ranged:
            per = -(-split.frames // batch) * batch  # whole batches: batch boundaries as in one process
            items = (_range_item(node, inputs, declared, read_as, r) for r in _batched(frames, per))
            results = (r for done in split.map(process_range, items) for r in done)
        elif stage.stateless and workers > 1:
            batches = (_raw_batch(b) for b in _batched(frames, max(BATCH, batch)))
            results = (r for done in ordered_map(_worker_process, batches, workers, _worker_init,
                                                  (spec.uses, spec.params)) for r in done)
        else:
            if not set_up:
                _setup(stage)
            results = (r for b in _batched(frames, batch) for r in _process_frames(stage, b))
        last_time = None
        for log_time, encoded, seconds, warnings in results:
            for topic, data, t in encoded:
                _write(writer, outputs, spec.name, topic, data, t if t is not None else log_time)
                if outlet is not None:
                    outlet.send(topic, outputs[topic], data, t if t is not None else log_time)
            writer.write(timing_topic(spec.name), TIMING_TYPE, _timing(spec.name, log_time, seconds), log_time)
            if outlet is not None:
                outlet.answered(log_time)
            latencies.append(seconds)
            for w in warnings:
                stage.warn(w)
            last_time = log_time
            if progress:
                progress.update()
        if (ranged or stage.stateless and workers > 1) and type(stage).finish is not Stage.finish:
            _setup(stage)  # the workers did the frames; finish() runs here
        for out in stage.finish():
            if outlet is not None:
                outlet.final(out.topic)
            t = out.log_time if out.log_time is not None else last_time
            _write(writer, outputs, spec.name, out.topic, REGISTRY.encode(outputs[out.topic], out.msg), t or 0)
    except BaseException:
        writer.abort()  # kept as <stage>.mcap.partial: never mistaken for a finished sidecar
        raise
    if outlet is not None:
        outlet.close()  # only a whole stage closes: its readers never finish on part of it
    seconds = time.time() - started
    lat = np.array(latencies) * 1000 if latencies else np.zeros(1)
    report = {"status": "run", "frames": len(latencies), "seconds": round(seconds, 3),
              "ms_per_frame": {"p50": round(float(np.percentile(lat, 50)), 3), "p90": round(float(np.percentile(lat, 90)), 3),
                               "p99": round(float(np.percentile(lat, 99)), 3), "max": round(float(lat.max()), 3)},
              "warnings": list(stage.warnings)}
    writer.close(provenance={
        "stage": spec.name, "uses": spec.uses, "stage_version": stage.version, "params": spec.params, "key": node.key,
        "files": node.files,
        "inputs": {t: keys[p] for t, p in sorted(node.providers.items())}, "code_version": code_version(),
        "started": _iso(started), "finished": _iso(time.time()), "frames": len(latencies),
        "seconds": round(seconds, 3), "warnings": list(stage.warnings)})
    if progress:
        progress.close()
    return report


def read_topics(declared: list[Input], providers: dict[str, str], session_topics) -> dict[str, str]:
    """{declared topic: topic read} for the session's images in another image transport: a stage
    asks for `.../image_raw` and gets `.../image_raw/compressed` under the name it asked for."""
    return {i.topic: image_topic(i.topic, session_topics) for i in declared
            if providers.get(i.topic) == "session" and image_topic(i.topic, session_topics) != i.topic}


def _as_declared(declared: list[Input], read_as: dict[str, str] | None) -> dict[str, str]:
    """{topic read: topic declared} of a stage's inputs."""
    return {(read_as or {}).get(i.topic, i.topic): i.topic for i in declared}


def _frames(messages, declared: list[Input], trigger: Input, stage: Stage, latest: dict | None = None,
            read_as: dict[str, str] | None = None, first: int = 0):
    """Yield (log_time, {topic: LogMessage}, index) per trigger message of `messages` (the stage's
    inputs merged in log-time order): all inputs with its log time,
    and the latest message of latched inputs (`latest` seeds them when reading from `start`).
    `index` counts the stage's frames from `first` (a range's first frame), so a stage that
    acts on every n-th frame picks the same ones in one process, on workers and in ranges.
    Frames missing a required input are skipped. `read_as` (from `read_topics`) names the topic
    a declared input is read from; the frame holds it under the declared name."""
    latched = {i.topic for i in declared if i.latched}
    required = [i.topic for i in declared if i.required and not i.latched]
    latest = dict(latest or {})
    group: dict = {}
    group_time = None
    skipped = 0
    index = first

    def flush():
        nonlocal skipped, index
        if trigger.topic not in group:
            return None
        if any(t not in group for t in required):
            skipped += 1
            return None
        msgs = {t: latest[t] for t in latched if t in latest}
        msgs.update(group)
        index += 1
        return group_time, msgs, index - 1

    as_declared = _as_declared(declared, read_as)
    for m in messages:
        if m.log_time != group_time:
            frame = flush()
            if frame:
                yield frame
            group, group_time = {}, m.log_time
        topic = as_declared[m.topic]
        if topic in latched:
            latest[topic] = m
        group[topic] = m
    frame = flush()
    if frame:
        yield frame
    if skipped:
        stage.warn(f"{skipped} frames lacked a required input and were skipped")


def _setup(stage: Stage) -> None:
    load_files(stage)
    stage.derived = DiskDerived()
    try:
        stage.setup()
    except StageError as exc:
        raise FlowError(f"{exc}.") from None


def _process_frames(stage: Stage, batch: list) -> list[tuple]:
    """Decode, process and encode a batch of frames: (log_time, encoded outputs, seconds, warnings)."""
    frames = [Frame(log_time, {t: m.decode() for t, m in msgs.items()}, index) for log_time, msgs, index in batch]
    declared = stage.outputs()
    before = len(stage.warnings)
    t0 = time.perf_counter()
    try:
        results = stage.process_batch(frames) if len(frames) > 1 else [stage.process(frames[0])]
    except StageError as exc:
        raise FlowError(f"{exc}.") from None
    seconds = (time.perf_counter() - t0) / len(frames)
    warnings = stage.warnings[before:]
    out = []
    for frame, outs in zip(frames, results):
        encoded = []
        for o in outs:
            if o.topic not in declared:
                raise FlowError(f"stage {stage.name} returned {o.topic}, which it does not declare as an output.")
            encoded.append((o.topic, REGISTRY.encode(declared[o.topic], o.msg), o.log_time))
        out.append((frame.log_time, encoded, seconds, warnings))
        warnings = []
    return out


def _batched(frames, size: int):
    batch = []
    for frame in frames:
        batch.append(frame)
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch


def _range_item(node: Planned, inputs: list[Path], declared: list[Input], read_as: dict, frames: list) -> tuple:
    """What a worker needs to redo this range of frames from the files themselves: the time span
    and, per latched input, the log time of the message the first frame saw."""
    latched = {i.topic for i in declared if i.latched}
    seeds = {t: m.log_time for t, m in frames[0][1].items() if t in latched}
    paths = [str(Path(p).resolve()) for p in inputs]
    return (node.spec.uses, node.spec.params, node.files, paths, frames[0][0], frames[-1][0] + 1, seeds, read_as,
            frames[0][2])


_RANGE_STAGES: dict = {}  # set-up stages of this worker process, reused by its next ranges


def process_range(item: tuple) -> list[tuple]:
    """One range of a stateless stage, read from the log files (a shared path on a cluster):
    the same (log_time, encoded, seconds, warnings) per frame as the single process gives."""
    uses, params, files, paths, start, end, seeds, read_as, first = item
    cache_key = json.dumps([uses, params, files], sort_keys=True)
    stage = _RANGE_STAGES.get(cache_key)
    if stage is None:
        stage = stage_class(uses)(**params)
        _setup(stage)
        _RANGE_STAGES.clear()  # one stage at a time: a worker moves on to the next stage's ranges
        _RANGE_STAGES[cache_key] = stage
    stage.warnings = []  # warnings of this range only; the runner merges them
    reader = LogReader(paths)
    latest = {}
    for topic, t in seeds.items():
        for m in reader.messages([read_as.get(topic, topic)], t, t + 1):
            latest[topic] = m
    declared = stage.inputs()
    trigger = next((i for i in declared if i.trigger), next(i for i in declared if not i.latched))
    size = max(1, int(stage.config.get("batch", 1)))
    frames = _frames(reader.messages(list(_as_declared(declared, read_as)), start, end), declared, trigger, stage,
                     latest, read_as, first)
    return [r for b in _batched(frames, size) for r in _process_frames(stage, b)]


def _raw_batch(batch: list) -> list:
    """Frames as plain (type, bytes, schema) tuples, to send to a worker process."""
    return [(log_time, {t: (m.type, m.data, m.schema.data if m.schema else b"") for t, m in msgs.items()}, index)
            for log_time, msgs, index in batch]


_WORKER_STAGE: Stage | None = None


_WORKER_TYPES = REGISTRY.layer()  # a worker process's own registry of the input types it was sent


def _worker_init(uses: str, params: dict) -> None:
    global _WORKER_STAGE
    _WORKER_STAGE = stage_class(uses)(**params)
    _setup(_WORKER_STAGE)


def _worker_process(batch) -> list:
    frames = []
    for log_time, raw, index in batch:
        msgs = {}
        for topic, (typ, data, schema) in raw.items():
            if typ not in _WORKER_TYPES and schema:
                _WORKER_TYPES.add_schema_text(typ, schema.decode())
            msgs[topic] = _Raw(typ, data)
        frames.append((log_time, msgs, index))
    size = max(1, int(_WORKER_STAGE.config.get("batch", 1)))
    return [r for i in range(0, len(frames), size) for r in _process_frames(_WORKER_STAGE, frames[i:i + size])]


class _Raw:
    """The part of a LogMessage a worker needs: its type and bytes."""

    def __init__(self, type_name: str, data: bytes):
        self.type, self.data = type_name, data

    def decode(self):
        return _WORKER_TYPES.decode(self.type, self.data)


def _write(writer: LogWriter, outputs: dict, stage: str, topic: str, data: bytes, log_time: int) -> None:
    if topic not in outputs:
        raise FlowError(f"stage {stage} returned {topic}, which it does not declare as an output.")
    writer.write(topic, outputs[topic], data, log_time)


def _timing(stage: str, log_time: int, seconds: float):
    return REGISTRY.new(TIMING_TYPE, header=messages.header(log_time), stage=stage, seconds=seconds)


def _link(src: Path, dst: Path) -> None:
    tmp = dst.with_name(dst.name + ".partial")
    tmp.unlink(missing_ok=True)
    try:
        os.link(src, tmp)
    except OSError:
        shutil.copyfile(src, tmp)
    os.replace(tmp, dst)


def _iso(t: float) -> str:
    return datetime.fromtimestamp(t, tz=timezone.utc).isoformat(timespec="seconds")


def list_runs(session: Session) -> list[dict]:
    """Name, date, flow, stages (run or reused) and total time of each run of a session."""
    rows = []
    for run in session.runs():
        problem = run_problem(session, run)
        if problem:
            rows.append({"run": run, "finished": "", "flow": "?", "stages": {}, "seconds": None,
                         "state": "incomplete", "problem": problem})
            continue
        rep = json.loads((session.run_dir(run) / REPORT).read_text())
        rows.append({"run": run, "finished": rep.get("finished", ""), "flow": rep.get("flow", "?"),
                     "stages": {k: v.get("status") for k, v in rep.get("stages", {}).items()},
                     "seconds": rep.get("seconds"), "state": "complete"})
    return rows
