"""One pass over the log for several stages at once: each frame is read and decoded once.

A pass is a set of stages that run concurrently, one thread each (stateless stages with
`--workers` still fan out to worker processes from their thread). A hub thread reads the
session and the sidecars already on disk in log-time order, decodes every message once and
hands it to each stage that reads its topic. A stage that reads another stage of the same
pass gets that stage's messages in memory, encoded and decoded exactly as they would be read
back from its sidecar, so every sidecar is byte for byte what a stage-by-stage run writes.

Order: every source of a stage (the hub, each upstream stage) publishes a watermark, a log
time before which it will send nothing more. A stage sees a message only once every source's
watermark is past it, so its frames are grouped exactly as they would be from the merged
files. An upstream stage's watermark is the oldest frame it has taken in and not yet answered
(or its input frontier when none is pending): outputs of `process` are stamped with their
frame's log time or later. What a stage writes only in `finish` cannot be streamed; the
planner puts its readers into a later pass (`Stage.final_topics`).

Memory: the hub stays at most `window` frames ahead of the slowest busy stage, so a pass holds
a bounded number of frames whatever the session's length. The window covers the frames a stage
may hold back (its batch, its workers' queue). A stage downstream of one whose frames are sparse
(material, triggered by detections on every third frame) waits on a lag counted in that stage's
frames, several windows of disk frames: while it is idle (nothing queued, waiting for its
upstream) the hub does not wait for it, up to IDLE_WINDOWS windows. Past that, with every stage
idle, nothing can move, and the pass stops with one sentence instead of hanging.
"""

from __future__ import annotations

import contextvars
import heapq
import math
import queue
import threading
from collections import deque
from typing import Callable, Iterable, Iterator

from matlens.schemas import REGISTRY
from matlens.flows.errors import FlowError

DISK = "disk"  # the source name of the hub (session and finished sidecars)


IDLE_WINDOWS = 4  # how far past its limit an idle stage's feed may fill before the pass is declared stalled


class Aborted(Exception):
    """Another thread of the pass failed; this one stops without writing a finished sidecar."""


class Decoded:
    """A log message decoded once by the hub and shared, read-only, by every stage that reads it."""

    __slots__ = ("topic", "type", "log_time", "data", "schema", "_msg")

    def __init__(self, m, msg):
        self.topic, self.type, self.log_time, self.data, self.schema = m.topic, m.type, m.log_time, m.data, m.schema
        self._msg = msg

    def decode(self, registry=None):
        return self._msg


class Emitted:
    """A message a stage of the pass wrote, decoded from its bytes like a read of its sidecar."""

    __slots__ = ("topic", "type", "log_time", "data", "schema", "_msg", "_lock")

    def __init__(self, topic: str, type_name: str, data: bytes, log_time: int):
        self.topic, self.type, self.data, self.log_time, self.schema = topic, type_name, data, log_time, None
        self._msg = None
        self._lock = threading.Lock()

    def decode(self, registry=None):
        with self._lock:
            if self._msg is None:
                self._msg = REGISTRY.decode(self.type, self.data)
            return self._msg


class Feed:
    """The input of one stage: messages from its sources, released in log-time order."""

    def __init__(self, stage: str, sources: Iterable[str], abort: threading.Event, limit: int):
        self.stage, self.limit = stage, limit
        self.marks = {s: -math.inf for s in sources}
        self.abort = abort
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._heap: list = []
        self._seq = 0
        self.released = -math.inf  # log time of the last message given to the stage
        self.pending_disk = 0       # hub messages taken in and not yet given to the stage
        self.idle = False           # the stage waits for input: holding the hub back would stall it
        self._room = threading.Condition()
        self.on_wait: Callable[[], None] | None = None  # called before blocking (the stage's watermark)

    def put(self, source: str, msg) -> None:
        self._push((source, msg), disk=source == DISK)

    def mark(self, source: str, log_time: float) -> None:
        self._push((source, log_time))

    def wake(self) -> None:
        self._push(None)
        with self._room:
            self._room.notify_all()

    def _push(self, item, disk: bool = False) -> None:
        """Queue an item; under the lock the stage checks its queue with, so `idle` is never
        left set on a stage that has input."""
        with self._room:
            if disk:
                self.pending_disk += 1
            self._queue.put(item)
            self.idle = False

    def wait_room(self, feeds: list["Feed"]) -> None:
        """The hub waits here while this stage holds `limit` of its messages unread, unless the
        stage is idle, waiting for an upstream stage that may need more frames first (see the
        module docstring), and holds less than IDLE_WINDOWS times its limit. `feeds`: every
        feed of the pass, all idle meaning that no stage can move."""
        with self._room:
            while self.pending_disk > self.limit and not self.abort.is_set():
                if self.idle and self.pending_disk <= IDLE_WINDOWS * self.limit:
                    return
                if self.idle and all(f.idle for f in feeds):
                    raise FlowError(f"the one-pass run stalled: {self.stage} holds {self.pending_disk} messages "
                                    f"waiting for a stage of its pass that answers too rarely; run it with "
                                    f"--stage-by-stage.")
                self._room.wait(0.5)

    def messages(self) -> Iterator:
        while True:
            low = min(self.marks.values(), default=math.inf)
            while self._heap and self._heap[0][0] < low:
                t, _, source, m = heapq.heappop(self._heap)
                self.released = t
                if source == DISK:
                    with self._room:
                        self.pending_disk -= 1
                        self._room.notify_all()
                yield m
            if low == math.inf and not self._heap:
                return
            if self.on_wait is not None and self._queue.empty():
                self.on_wait()
            with self._room:
                if self._queue.empty():
                    self.idle = True
                    self._room.notify_all()
            item = self._queue.get()
            if item is None or self.abort.is_set():
                raise Aborted()
            source, x = item
            if isinstance(x, (int, float)):
                self.marks[source] = max(self.marks[source], x)
                continue
            if x.log_time < self.marks[source]:
                raise FlowError(f"stage {source} wrote {x.topic} at {x.log_time} ns, before a frame it had answered, "
                                f"so {self.stage} cannot read it in the same pass; declare the topic in "
                                f"{source}'s final_topics().")
            heapq.heappush(self._heap, (x.log_time, self._seq, source, x))
            self._seq += 1


class Outlet:
    """What a running stage sends to the stages of its pass that read it, and its watermark."""

    def __init__(self, stage: str, feeds: dict[str, list[Feed]], feed_in: Feed | None):
        self.stage = stage
        self.feeds = feeds          # topic -> feeds of the stages that read it
        self.feed_in = feed_in      # this stage's own input (its frontier)
        self.inflight: deque = deque()
        self._mark = -math.inf
        if feed_in is not None:
            feed_in.on_wait = self.publish

    def consumers(self) -> list[Feed]:
        return list({id(f): f for fs in self.feeds.values() for f in fs}.values())

    def track(self, frames: Iterator) -> Iterator:
        """The stage's frames, remembered until answered (they hold the watermark back)."""
        for frame in frames:
            self.inflight.append(frame[0])
            yield frame

    def send(self, topic: str, type_name: str, data: bytes, log_time: int) -> None:
        feeds = self.feeds.get(topic)
        if feeds:
            msg = Emitted(topic, type_name, data, log_time)
            for f in feeds:
                f.put(self.stage, msg)

    def answered(self, log_time: int) -> None:
        if self.inflight and self.inflight[0] == log_time:
            self.inflight.popleft()
        self.publish()

    def publish(self) -> None:
        frontier = self.feed_in.released if self.feed_in is not None else -math.inf
        mark = min(self.inflight[0], frontier) if self.inflight else frontier
        if mark > self._mark:
            self._mark = mark
            for f in self.consumers():
                f.mark(self.stage, mark)

    def final(self, topic: str) -> None:
        if topic in self.feeds:
            raise FlowError(f"stage {self.stage} wrote {topic} in finish(), which a stage of the same pass reads; "
                            f"declare it in {self.stage}'s final_topics().")

    def close(self) -> None:
        for f in self.consumers():
            f.mark(self.stage, math.inf)


def hub(messages: Iterator, feeds: dict[str, list[Feed]], all_feeds: list[Feed], abort: threading.Event) -> None:
    """Read the disk log once, decode each message once, hand it to the stages that read it."""
    current = None
    for m in messages:
        if abort.is_set():
            raise Aborted()
        if m.log_time != current:
            current = m.log_time
            for f in all_feeds:
                f.mark(DISK, current)
                f.wait_room(all_feeds)
        readers = feeds.get(m.topic)
        if readers:
            shared = Decoded(m, m.decode())
            for f in readers:
                f.put(DISK, shared)
    for f in all_feeds:
        f.mark(DISK, math.inf)


def run_threads(jobs: dict[str, Callable[[], object]], abort: threading.Event, feeds: list[Feed]) -> dict:
    """Run the jobs (the hub and the stages) on threads; the first failure stops them all and is raised."""
    results: dict = {}
    errors: list[BaseException] = []

    def body(name, fn):
        try:
            results[name] = fn()
        except BaseException as exc:  # noqa: BLE001 - re-raised in the caller's thread
            errors.append(exc)
            abort.set()
            for f in feeds:
                f.wake()

    threads = [threading.Thread(target=contextvars.copy_context().run, args=(body, name, fn), name=f"matlens-{name}",
                                daemon=True) for name, fn in jobs.items()]
    for t in threads:
        t.start()
    try:
        for t in threads:
            while t.is_alive():
                t.join(0.5)
    except BaseException:
        abort.set()
        for f in feeds:
            f.wake()
        for t in threads:
            t.join()
        raise
    real = [e for e in errors if not isinstance(e, Aborted)]
    if real or errors:
        raise (real or errors)[0]
    return results
