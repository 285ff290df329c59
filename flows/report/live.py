"""`matlens record ... --view spawn|web|FILE.rrd`: what the rover records, shown while it records.

The recorder hands every recorded frame to `LiveView.offer`, which never waits: the preview
keeps only the newest frame in a one-slot queue, and its own thread logs that frame to Rerun
(at most MAX_HZ a second)
(colour, depth and the colour camera's pinhole, on the same `message_log_time` timeline as
`matlens view`). A viewer slower than the camera therefore skips preview frames (counted), never
recorded ones, and the recording is the same with or without a view: the preview only reads
the arrays the writer also writes.

With `flow`, the flow's stateless stages (detect, material, ...) run on the newest frame in the
same thread, and their boxes appear over the colour image labelled "class · material p"; stateful
stages (slam, map) need every frame in order and are left to `matlens run`.
"""

from __future__ import annotations

import copy
import queue
import threading
from pathlib import Path

import cv2
import numpy as np

from matlens.schemas import messages
from matlens.schemas.topics import (BOX_MATERIALS, CLASSIFIED, COLOR, COLOR_INFO, DEPTH, DEPTH_INFO, DETECTIONS,
                                    MATERIAL_COLORS, OPTICAL)
from matlens.stages.base import Frame
from matlens.stages.geometry import box_corners

from matlens.flows.errors import SourceError
from matlens.flows.log.output import check_output
from matlens.flows.report.view import DEPTH_PNG, JPEG_QUALITY, encode_image

TIMELINE = "message_log_time"  # as `matlens view`, so a live .rrd and a viewed session line up
WEB_PORT = 9090
MAX_HZ = 10.0  # preview frames a second at most: the rest of the core stays the recorder's


def check_view(view: str, out: Path) -> None:
    """Refuse a bad --view before anything is recorded."""
    if view in ("spawn", "web"):
        return
    if not view.endswith(".rrd"):
        raise SourceError(f"--view takes spawn, web or a FILE.rrd to write, not {view!r}.")
    check_output(Path(view), [])


class LiveView:
    """One Rerun stream fed from its own thread; `close()` returns what it showed."""

    def __init__(self, view: str, info, flow: str | None, name: str):
        import rerun as rr

        # its own copy: the view stamps it with the frame it shows, while the recorder's writer
        # stamps its own with the frame it writes (one shared object let a recorded camera_info
        # carry the stamp of the frame the view was showing)
        self.rr, self.info = rr, copy.deepcopy(info)
        self.stages = _stateless_stages(flow) if flow else []
        self.rec = rr.RecordingStream("matlens-record", recording_id=f"matlens-record-{name}")
        self.path = None
        if view == "spawn":
            self.rec.spawn()
        elif view == "web":
            url = self.rec.serve_grpc()
            rr.serve_web_viewer(web_port=WEB_PORT, open_browser=False, connect_to=url)
            print(f"live view on http://localhost:{WEB_PORT}", flush=True)
        else:
            self.path = Path(view)
            self._tmp = self.path.with_name(self.path.name + ".partial")
            self.rec.save(str(self._tmp))
        w, h = int(info.width), int(info.height)
        self.rec.log("camera", rr.Pinhole(image_from_camera=np.asarray(info.k, np.float64).reshape(3, 3),
                                          resolution=[w, h]), static=True)
        self.slot: queue.Queue = queue.Queue(maxsize=1)
        self.shown = self.skipped = 0
        self.error: BaseException | None = None
        self.stopping = threading.Event()
        self._thread = threading.Thread(target=self._run, name="matlens-live-view", daemon=True)
        self._thread.start()

    def offer(self, item) -> None:
        """Called by the capture for every recorded frame; replaces a frame the view has not taken."""
        while True:
            try:
                self.slot.put_nowait(item)
                return
            except queue.Full:
                try:
                    self.slot.get_nowait()
                    self.skipped += 1
                except queue.Empty:
                    pass

    def _run(self) -> None:
        import time

        next_at = 0.0
        while True:
            self.stopping.wait(max(0.0, next_at - time.monotonic()))
            item = self.slot.get()
            next_at = time.monotonic() + 1.0 / MAX_HZ
            if item is None:
                return
            if self.error is not None:
                continue
            try:
                self._show(*item[:3])
                self.shown += 1
            except BaseException as exc:  # a broken viewer stops the preview, never the recording
                self.error = exc

    def _show(self, t: int, rgb: np.ndarray, depth: np.ndarray) -> None:
        rr, rec = self.rr, self.rec
        rec.set_time(TIMELINE, timestamp=np.datetime64(t, "ns"))
        jpeg = encode_image(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        rec.log("camera/color", rr.EncodedImage(contents=jpeg, media_type="image/jpeg"))  # compact, as `view`
        rec.log("camera/depth", rr.EncodedDepthImage(blob=encode_image(".png", np.ascontiguousarray(depth), DEPTH_PNG),
                                                     media_type="image/png", colormap="turbo"))
        if self.stages:
            self._detect(t, rgb, depth)

    def _detect(self, t: int, rgb: np.ndarray, depth: np.ndarray) -> None:
        hdr = messages.header(t, OPTICAL)
        self.info.header = hdr
        have = {COLOR: messages.image(hdr, rgb, "rgb8"), DEPTH: messages.image(hdr, depth, "16UC1"),
                COLOR_INFO: self.info, DEPTH_INFO: self.info}
        for stage in self.stages:
            wanted = {i.topic: have[i.topic] for i in stage.inputs() if i.topic in have}
            if any(i.required and i.topic not in wanted for i in stage.inputs()):
                continue
            for o in stage.process(Frame(t, wanted)):
                have[o.topic] = o.msg
        dets = have.get(CLASSIFIED, have.get(DETECTIONS))  # the classified copy: the same boxes, with classes
        if dets is None:
            return
        mats = {m.detection_id: m for m in have[BOX_MATERIALS].materials} if BOX_MATERIALS in have else {}
        labels, colors = [], []
        for d in dets.detections:
            name = d.results[0].hypothesis.class_id if d.results else "?"
            m = mats.get(d.id)
            labels.append(f"{name} · {m.label} {m.confidence:.2f}" if m else name)
            colors.append(MATERIAL_COLORS.get(m.label, (255, 255, 255)) if m else (255, 255, 255))
        corners = np.array([box_corners(d.bbox) for d in dets.detections], np.float64).reshape(-1, 4)
        self.rec.log("camera/detections", self.rr.Boxes2D(array=corners, array_format=self.rr.Box2DFormat.XYXY,
                                                          labels=labels, colors=colors))

    def close(self) -> dict:
        self.stopping.set()
        self.slot.put(None)  # after the frame in the slot, which is shown
        self._thread.join()
        self.rec.flush()
        if self.path is not None:
            self.rec.disconnect()
            self._tmp.replace(self.path)
        out = {"shown": self.shown, "skipped": self.skipped, "path": str(self.path) if self.path else None}
        if self.error is not None:
            out["error"] = f"{type(self.error).__name__}: {self.error}"
        return out


def _stateless_stages(ref: str) -> list:
    """The flow's stateless stages, set up as the runner sets them up."""
    from matlens.flows.pipeline.flowdef import load_flow
    from matlens.flows.pipeline.runner import load_files

    stages = [spec.stage for spec in load_flow(ref).stages if spec.stage.stateless]
    if not stages:
        raise SourceError(f"flow {ref} has no stateless stage (detect, material) to run on live frames.")
    for stage in stages:
        load_files(stage)
        stage.setup()
    return stages
