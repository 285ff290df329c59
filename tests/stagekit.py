"""Small stages for the runner's tests: real stages, importable by worker processes."""

from __future__ import annotations

import time

import numpy as np

from matlens.schemas import REGISTRY
from matlens.stages.base import Frame, Input, Output, Param, Stage, StageError

RGB = "/camera/camera/color/image_raw"
DEPTH = "/camera/camera/aligned_depth_to_color/image_raw"
INFO = "/camera/camera/color/camera_info"


def _detections(header, scores: list[float], ids: list[str]):
    dets = []
    for score, i in zip(scores, ids):
        hyp = REGISTRY.new("vision_msgs/msg/ObjectHypothesisWithPose",
                           hypothesis=REGISTRY.new("vision_msgs/msg/ObjectHypothesis", class_id="stat", score=score))
        dets.append(REGISTRY.new("vision_msgs/msg/Detection2D", header=header, results=[hyp], id=i))
    return REGISTRY.new("vision_msgs/msg/Detection2DArray", header=header, detections=dets)


class ImageStats(Stage):
    """Stateless: mean colour and valid-depth fraction of each frame, times a gain."""

    name = "imagestats"
    version = "1"
    stateless = True
    params = (Param("gain", float, 1.0, min=0.0), Param("sleep", float, 0.0, min=0.0))

    def inputs(self):
        return [Input(RGB, trigger=True), Input(DEPTH), Input(INFO, latched=True)]

    def outputs(self):
        return {"/test/stats": "vision_msgs/msg/Detection2DArray"}

    def final_topics(self):
        return set()  # one answer per frame: its readers run beside it in one pass

    def process(self, frame: Frame):
        if self.config["sleep"]:
            time.sleep(self.config["sleep"])
        rgb, depth = frame.messages[RGB], frame.messages[DEPTH]
        assert frame.messages[INFO].width == rgb.width  # latched camera info arrives with every frame
        mean = float(np.asarray(rgb.data).mean()) * self.config["gain"]
        valid = float((depth.data.view(np.uint16) > 0).mean())
        if valid < 0.2:
            self.warn("little valid depth")
        return [Output("/test/stats", _detections(rgb.header, [mean, valid], ["mean", "valid"]))]


class SetupClock(ImageStats):
    """ImageStats on a topic of its own whose setup takes `setup_s` seconds; every instance notes
    when it finished setting up and when it processed a frame in `events`."""

    name = "setupclock"
    params = ImageStats.params + (Param("setup_s", float, 0.0, min=0.0), Param("topic", str, "/test/clock"))
    events: list[tuple[str, float]] = []  # ("set up" or "frame", time.monotonic())

    def outputs(self):
        return {self.config["topic"]: "vision_msgs/msg/Detection2DArray"}

    def setup(self):
        time.sleep(self.config["setup_s"])
        SetupClock.events.append(("set up", time.monotonic()))

    def process(self, frame: Frame):
        SetupClock.events.append(("frame", time.monotonic()))
        out = super().process(frame)[0]
        return [Output(self.config["topic"], out.msg)]


class FailingStats(ImageStats):
    """ImageStats that fails on frame `fail_at`, as a stage with a bug or bad input does."""

    name = "failingstats"
    params = ImageStats.params + (Param("fail_at", int, 5, "the frame to fail on, from 0"),)

    def setup(self):
        self.n = 0

    def process(self, frame: Frame):
        if self.n == self.config["fail_at"]:
            raise StageError(f"failingstats: failing on frame {self.n} as asked")
        self.n += 1
        return super().process(frame)


class Accumulate(Stage):
    """Stateful: a running sum of the upstream score, and one summary at the end."""

    name = "accumulate"
    version = "1"
    params = (Param("scale", float, 1.0),)

    def setup(self):
        self.total, self.count, self.header = 0.0, 0, None

    def inputs(self):
        return [Input("/test/stats", trigger=True)]

    def outputs(self):
        return {"/test/total": "vision_msgs/msg/Detection2DArray"}

    def process(self, frame: Frame):
        msg = frame.messages["/test/stats"]
        self.total += msg.detections[0].results[0].hypothesis.score * self.config["scale"]
        self.count += 1
        self.header = msg.header
        return [Output("/test/total", _detections(msg.header, [self.total], ["total"]))]

    def finish(self):
        t = self.header.stamp.sec * 10**9 + self.header.stamp.nanosec
        return [Output("/test/total", _detections(self.header, [self.total / max(self.count, 1)], ["mean"]), log_time=t + 1)]


class LateTotal(Accumulate):
    """Says it answers only per frame, yet writes its summary in finish(): a wrong declaration."""

    name = "latetotal"

    def final_topics(self):
        return set()


class NeedsPoses(Stage):
    """Reads a topic no test flow provides."""

    name = "needsposes"

    def inputs(self):
        return [Input("/matlens/slam/trajectory", trigger=True)]

    def outputs(self):
        return {"/test/none": "vision_msgs/msg/Detection2DArray"}


class EveryThirdKeyframe(Stage):
    """Stands in for SLAM's tracking states: every third frame is a keyframe."""

    name = "keyframes"

    def setup(self):
        self.n = 0

    def inputs(self):
        return [Input(RGB, trigger=True)]

    def outputs(self):
        return {"/matlens/slam/state": "matlens_msgs/msg/TrackingState"}

    def process(self, frame: Frame):
        state = REGISTRY.new("matlens_msgs/msg/TrackingState", header=frame.messages[RGB].header, state=1,
                             keyframe=self.n % 3 == 0, keyframe_id=self.n // 3)
        self.n += 1
        return [Output("/matlens/slam/state", state)]


class SparseStats(ImageStats):
    """ImageStats on every `every`-th frame only (as detect.every does); the rest get no answer."""

    name = "sparsestats"
    stateless = False
    params = ImageStats.params + (Param("every", int, 8, min=1),)

    def setup(self):
        self.n = 0

    def process(self, frame: Frame):
        self.n += 1
        return super().process(frame) if (self.n - 1) % self.config["every"] == 0 else []


class Batched(Stage):
    """Answers its frames `batch` at a time (as the material stage's batches do), one per frame."""

    name = "batched"
    params = (Param("batch", int, 12, min=1),)

    def inputs(self):
        return [Input("/test/stats", trigger=True)]

    def outputs(self):
        return {"/test/batched": "vision_msgs/msg/Detection2DArray"}

    def final_topics(self):
        return set()

    def process_batch(self, frames: list[Frame]):
        return [[Output("/test/batched", f.messages["/test/stats"])] for f in frames]

    def process(self, frame: Frame):
        return self.process_batch([frame])[0]


class Joiner(Stage):
    """Every colour frame, with the upstream's answer where there is one (as the map reads detections)."""

    name = "joiner"

    def inputs(self):
        return [Input(RGB, trigger=True), Input("/test/batched", required=False)]

    def outputs(self):
        return {"/test/joined": "vision_msgs/msg/Detection2DArray"}

    def final_topics(self):
        return set()

    def process(self, frame: Frame):
        up = frame.get("/test/batched")
        return [Output("/test/joined", up)] if up is not None else []
