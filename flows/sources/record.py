"""`matlens record OUT`: a D435 (or a RealSense .bag/.db3 played as one) straight into a session.

The capture thread (the main one) only waits for framesets, aligns depth to colour with
`rs.align`, copies the pixels and hands them to a bounded queue; a writer thread turns them
into messages and writes the MCAP (whose chunks compress on threads of their own). When the
queue is full the frame is dropped and counted, so capture never waits on the disk. A file
played with `--from-file` is not a live source: there the capture waits for the writer
instead, and nothing is dropped, unless `--real-time` plays it at its recorded pace, which
behaves like the camera (dropping when the writer falls behind).

Decisions:
- Topics, frame ids and messages are those of `matlens import` (realsense-ros 4.x names,
  rgb8 colour, 16UC1 depth in millimetres, colour CameraInfo on both info topics), so a
  recorded session and an imported one of the same bag hold the same frame.
- Log time of a frame = its colour frame's device timestamp, mapped to host time with one
  offset per session: global- and system-time stamps are host time already; hardware-clock
  stamps are anchored at the first colour frame's "time of arrival" metadata (host ms; the
  wall clock when the camera lacks it). `matlens import` maps an SDK bag's stamps the same way.
- Dropped frames: `dropped_queue` (the writer fell behind) plus `dropped_camera` (gaps in
  the colour frame counter: frames the camera or USB lost before they reached us).
- Ctrl-C and SIGTERM stop the capture; what is queued is written and the file is closed.
  A killed recorder leaves `session.mcap.partial`, every complete chunk of which
  `matlens repair OUT/session.mcap.partial -o OUT/session.mcap` recovers; a new recording into
  that folder refuses to start until that is done, so the remains are never overwritten.
- Chunks are lz4-compressed, not zstd as elsewhere: the recorder is the one writer with a
  real-time budget, and on a 640x480 RGB-D stream lz4 costs about half of zstd level 1's CPU
  for files about a third larger (bench/record.py; every MCAP reader, Rerun's included, takes
  both). `matlens bundle` or any matlens writer recompresses with zstd.
- Images go out in `--transport compressed` by default (JPEG colour, lossless compressedDepth;
  stages/images.py), encoded on the writer thread: about 0.2 core more than raw for a fifth of
  the bytes (README "Image transport").
- Lens distortion: the SDK's Brown-Conrady variants become "plumb_bob" with the SDK's five
  coefficients (zero on the D435's colour stream).
"""

from __future__ import annotations

import copy
import os
import queue
import signal
import threading
import time
from pathlib import Path

import numpy as np

from matlens.schemas import REGISTRY, messages
from matlens.schemas.topics import COLOR_INFO, DEPTH_INFO, OPTICAL
from matlens.flows.sources import RECORD_TRANSPORT, check_transport
from matlens.stages.images import JPEG_QUALITY, camera_images

from matlens.flows.errors import SourceError
from matlens.flows.log.writer import LogWriter
from matlens.flows.progress import Progress
from matlens.flows.log.session import SESSION_FILE, writes_session

QUEUE_FRAMES = 64  # about 2 s at 30 fps, 100 MB of 640 x 480 colour + depth
NO_FRAMES_S = 5.0  # a live camera silent this long has stopped
COMPRESSION = "lz4"  # chunks: see the module docstring
CAMERA_QUEUE = 30  # framesets librealsense holds for a busy capture loop (1 s at 30 fps, 45 MB at 640x480)


def record(out: Path, serial: str | None = None, duration: float | None = None, width: int | None = None,
           height: int | None = None, fps: int | None = None, from_file: Path | None = None, real_time: bool = False,
           quiet: bool = False, replay: Path | None = None, view: str | None = None, flow: str | None = None,
           repeat: int = 1, transport: str = RECORD_TRANSPORT, jpeg_quality: int = JPEG_QUALITY) -> dict:
    """Checked first (nothing is created for a bad request), then recorded under the session's lock.

    width, height and fps default to 640 x 480 at 30 for a camera and to the session's own for
    `replay` (a software D435 playing a session, `repeat` times over); `view` streams a preview to
    Rerun ("spawn", "web" or an .rrd path), with `flow`'s stateless stages on the newest frame;
    `transport` is the image transport of colour and depth (stages/images.py)."""
    import math

    if duration is not None and not (math.isfinite(duration) and 0 < duration <= 86400):
        raise SourceError(f"--duration must be within (0, 86400] seconds, not {duration!r}.")
    if from_file is not None and replay is not None:
        raise SourceError("give either --from-file or --replay, not both.")
    if not (1 <= repeat <= 10000) or (repeat > 1 and replay is None):
        raise SourceError(f"--repeat plays a --replay session 1 to 10000 times, not {repeat!r}.")
    if replay is None:
        width, height, fps = width or 640, height or 480, fps or 30
    if not all(v is None or lo <= v <= hi for v, lo, hi in ((width, 16, 1920), (height, 16, 1080), (fps, 1, 90))):
        raise SourceError(f"--width must be within [16, 1920], --height [16, 1080] and --fps [1, 90], not "
                          f"{width}x{height} at {fps}.")
    check_transport(transport, jpeg_quality)
    if flow is not None and view is None:
        raise SourceError("--flow runs stages for the live view only; give --view spawn|web|FILE.rrd too.")
    if view is not None:
        from matlens.flows.report.live import check_view

        check_view(view, Path(out))
    return _record(out, serial, duration, width, height, fps, from_file, real_time, quiet, replay, view, flow, repeat,
                   (transport, jpeg_quality))


@writes_session
def _record(out: Path, serial: str | None, duration: float | None, width: int | None, height: int | None,
            fps: int | None, from_file: Path | None, real_time: bool, quiet: bool, replay: Path | None = None,
            view: str | None = None, flow: str | None = None, repeat: int = 1, images: tuple = ("raw", JPEG_QUALITY)) -> dict:
    path = Path(out) / SESSION_FILE
    try:
        import pyrealsense2 as rs
    except ImportError:
        raise SourceError("pyrealsense2 is not installed (PyPI has it for x86-64 Linux and Windows; elsewhere build "
                        "librealsense with its Python bindings), so matlens cannot record.") from None

    stop = threading.Event()
    main = threading.current_thread() is threading.main_thread()  # signal handlers live in the main thread only
    handlers = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)} if main else {}
    try:  # from here a signal only sets `stop`: no moment leaves a half-written file behind
        return _open_and_capture(rs, path, stop, serial, duration, width, height, fps, from_file, real_time, quiet,
                                 replay, view, flow, repeat, images)
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)


def _open_and_capture(rs, path: Path, stop: threading.Event, serial, duration, width, height, fps, from_file,
                      real_time, quiet, replay, view, flow, repeat, images) -> dict:
    camera = None
    if replay is not None:
        from matlens.flows.sources.replay import SoftwareD435

        camera = SoftwareD435(rs, Path(replay), real_time, repeat)
        width, height, fps = width or camera.width, height or camera.height, fps or camera.fps
    pipeline, config = rs.pipeline(), rs.config()
    if from_file is not None:
        from_file = Path(from_file)
        if not from_file.is_file():
            raise SourceError(f"{from_file} does not exist; give a RealSense recording (.bag or .db3).")
        config.enable_device_from_file(str(from_file), repeat_playback=False)
    else:
        devices = [camera.device] if camera else list(rs.context().query_devices())
        serials = [d.get_info(rs.camera_info.serial_number) for d in devices]
        if not serials:
            raise SourceError("no RealSense camera is connected; plug in the D435, play a recording with --from-file "
                              "FILE or a session with --replay SESSION.")
        if serial and serial not in serials:
            raise SourceError(f"no RealSense camera with serial {serial} is connected (connected: {', '.join(serials)}).")
        if camera:
            pipeline.set_device(camera.device)  # see replay.py: librealsense forgets `add_to` devices
        if serial:
            config.enable_device(serial)
        config.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
        config.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
    live = (from_file is None and camera is None) or real_time
    # A live source hands framesets to librealsense's own queue from its own thread: the camera
    # callback never waits on Python; a hiccup of the capture loop up to CAMERA_QUEUE frames long
    # costs nothing, a longer one drops the oldest (counted from the frame counter).
    frames_in = rs.frame_queue(CAMERA_QUEUE, keep_frames=True) if live else None
    try:
        profile = pipeline.start(config, frames_in) if live else pipeline.start(config)
    except RuntimeError as exc:
        what = f"{from_file} cannot be played" if from_file else f"the camera cannot stream {width}x{height} at {fps} fps"
        raise SourceError(f"{what} ({exc}).") from None
    preview = None
    try:
        device = profile.get_device()
        playback = device.as_playback() if from_file is not None else None
        if playback is not None:
            playback.set_real_time(real_time)
        depth_scale = device.first_depth_sensor().get_depth_scale()
        colour = profile.get_stream(rs.stream.color).as_video_stream_profile()
        profile.get_stream(rs.stream.depth)
    except RuntimeError as exc:
        pipeline.stop()
        raise SourceError(f"the {'recording' if from_file else 'camera'} lacks a colour or depth stream ({exc}).") from None
    info = _camera_info(rs, colour.get_intrinsics())
    if view is not None:
        from matlens.flows.report.live import LiveView

        try:
            preview = LiveView(view, info, flow, path.parent.name)
        except BaseException as exc:
            pipeline.stop()
            if isinstance(exc, (RuntimeError, OSError)):
                raise SourceError(f"the live view cannot start ({exc}); record without --view.") from None
            raise
    source = str(from_file.resolve()) if from_file else camera.source if camera else "camera"
    about = {"source": source, "depth_scale": repr(depth_scale), "transport": images[0], "jpeg_quality": str(images[1])}
    for key in ("name", "serial_number", "firmware_version"):
        if device.supports(getattr(rs.camera_info, key)):
            about[key] = device.get_info(getattr(rs.camera_info, key))

    sink = _Writer(path, info, depth_scale, about, images)
    progress = None if quiet else Progress("record", None)
    counts = {"frames": 0, "dropped_queue": 0, "dropped_camera": 0}
    if playback is not None:
        ended = lambda: playback.current_status() == rs.playback_status.stopped  # noqa: E731
    else:
        ended = camera.ended if camera else None
    view_result = None
    try:
        if camera:
            camera.start()
        wait = (lambda: _next_frameset(frames_in)) if live else (lambda: pipeline.try_wait_for_frames(200))
        _capture(wait, rs.align(rs.stream.color), ended, sink, stop, duration, counts, progress, live=live,
                 pace=camera.pace if camera else None, preview=preview)
    finally:
        if camera:
            camera.stop()
        pipeline.stop()
        try:
            result = sink.finish(counts, interrupted=stop.is_set())
        finally:
            if preview:
                view_result = preview.close()
    if view_result is not None:
        result["view"] = view_result
    if camera:
        result["feeder_cpu_s"] = camera.feeder_cpu_s
    if progress:
        progress.close()
    return result


def _next_frameset(frames_in):
    ok, frame = frames_in.try_wait_for_frame(200)
    return (True, frame.as_frameset()) if ok else (False, None)


def _capture(wait, align, ended, sink: _Writer, stop: threading.Event, duration: float | None,
             counts: dict, progress, live: bool, pace=None, preview=None) -> None:
    """`wait` gives the next frameset (ok, frames) or times out; `ended` tells a played source has nothing more (None for a camera); `pace` tells a software
    camera that played without real time that its frameset was taken; `preview` gets every recorded
    frame without ever waiting."""
    clock, first_t, last_n, silent_since = None, None, None, time.monotonic()
    while not stop.is_set() and sink.error is None:
        ok, frames = wait()
        if not ok:
            if ended is not None:
                if ended():
                    return
            elif time.monotonic() - silent_since > NO_FRAMES_S:
                raise SourceError(f"the camera sent no frames for {NO_FRAMES_S:.0f} s; check its USB 3 connection.")
            continue
        silent_since = time.monotonic()
        if pace is not None:
            pace()
        aligned = align.process(frames)
        c, d = aligned.get_color_frame(), aligned.get_depth_frame()
        if not c or not d:
            continue
        n = c.get_frame_number()
        if last_n is not None:
            if n <= last_n:
                continue  # the same colour frame again
            counts["dropped_camera"] += n - last_n - 1
        last_n = n
        if clock is None:
            clock = _clock_offset(c)
        t = int(round(c.get_timestamp() * 1e6)) + clock
        first_t = t if first_t is None else first_t
        if duration is not None and t - first_t >= duration * 1e9:
            return
        item = (t, np.asanyarray(c.get_data()).copy(), np.asanyarray(d.get_data()).copy(), time.monotonic())
        if not live:
            sink.queue.put(item)
        else:
            try:
                sink.queue.put_nowait(item)
            except queue.Full:
                counts["dropped_queue"] += 1
                continue
        counts["frames"] += 1
        if preview is not None:
            preview.offer(item)
        if progress:
            dropped = counts["dropped_queue"] + counts["dropped_camera"]
            progress.update(1, f"{dropped} dropped  {sink.bytes_written() / 1e6:.1f} MB written")


def _clock_offset(frame) -> int:
    """Nanoseconds to add to this camera's timestamps to get host time (see the module docstring)."""
    import pyrealsense2 as rs

    if frame.get_frame_timestamp_domain() != rs.timestamp_domain.hardware_clock:
        return 0
    arrival = rs.frame_metadata_value.time_of_arrival
    host_ns = frame.get_frame_metadata(arrival) * 10**6 if frame.supports_frame_metadata(arrival) else time.time_ns()
    return int(host_ns) - int(round(frame.get_timestamp() * 1e6))


def _camera_info(rs, intr):
    k = [intr.fx, 0.0, intr.ppx, 0.0, intr.fy, intr.ppy, 0.0, 0.0, 1.0]
    brown = (rs.distortion.brown_conrady, rs.distortion.inverse_brown_conrady, rs.distortion.modified_brown_conrady,
             rs.distortion.none)
    return REGISTRY.new("sensor_msgs/msg/CameraInfo", height=intr.height, width=intr.width,
                        distortion_model="plumb_bob" if intr.model in brown else str(intr.model).split(".")[-1],
                        d=np.array(intr.coeffs, np.float64), k=k, r=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
                        p=[intr.fx, 0.0, intr.ppx, 0.0, 0.0, intr.fy, intr.ppy, 0.0, 0.0, 0.0, 1.0, 0.0])


class _Writer:
    """The writer thread: queued (log time, colour, raw depth) become session messages."""

    def __init__(self, path: Path, info, depth_scale: float, about: dict, images: tuple = ("raw", JPEG_QUALITY)):
        self.log = LogWriter(path, compression=COMPRESSION)
        self.transport, self.jpeg_quality = images
        self.info, self.about = copy.deepcopy(info), about  # stamped per frame here alone (see LiveView)
        self.mm = depth_scale * 1000.0
        self.queue: queue.Queue = queue.Queue(maxsize=QUEUE_FRAMES)
        self.error: BaseException | None = None
        self.first = self.last = None
        self.latency: list[float] = []  # seconds from capture to written, per frame
        self._thread = threading.Thread(target=self._run, name="matlens-record-writer", daemon=True)
        self._thread.start()

    def bytes_written(self) -> int:
        try:
            return os.path.getsize(self.log.partial)
        except OSError:
            return 0

    def _run(self) -> None:
        written = 0
        while True:
            item = self.queue.get()
            if item is None:
                return
            if self.error is not None:
                continue  # keep draining so the capture never blocks on a dead writer
            try:
                self._write(*item)
                written += 1
                if written % 30 == 0:
                    self.log.flush()
            except BaseException as exc:  # disk full, ...: stop the capture, keep what was written
                self.error = exc

    def _write(self, t: int, rgb: np.ndarray, raw: np.ndarray, taken: float) -> None:
        depth = raw if abs(self.mm - 1.0) < 1e-6 else np.round(raw * self.mm).clip(0, 65535).astype(np.uint16)
        hdr = messages.header(t, OPTICAL)
        self.info.header = hdr
        w = self.log
        for topic, typ, msg in camera_images(hdr, rgb, depth, self.transport, self.jpeg_quality):
            w.write(topic, typ, msg, t, t)
        w.write(COLOR_INFO, "sensor_msgs/msg/CameraInfo", self.info, t, t)
        w.write(DEPTH_INFO, "sensor_msgs/msg/CameraInfo", self.info, t, t)
        self.first = t if self.first is None else self.first
        self.last = t
        self.latency.append(time.monotonic() - taken)

    def finish(self, counts: dict, interrupted: bool = False) -> dict:
        """Write what is queued, then close the file (or keep it `.partial` if writing failed)."""
        self.queue.put(None)
        self._thread.join()
        if self.error is not None:
            self.log.abort()
            raise SourceError(f"writing {self.log.path} failed ({type(self.error).__name__}: {self.error}); "
                            f"what was written is in {self.log.partial}.")
        if counts["frames"] == 0:
            self.log.abort()
            os.unlink(self.log.partial)
            if interrupted:
                raise SourceError("stopped before the first frame, so nothing was recorded.")
            raise SourceError("no complete colour and depth frameset arrived, so nothing was recorded.")
        self.log.add_metadata("matlens.record", {**self.about, **{k: str(v) for k, v in counts.items()}})
        path = self.log.close()
        span = (self.last - self.first) / 1e9
        lat = np.array(self.latency) * 1000
        return {**counts, "path": path, "seconds": span, "bytes": path.stat().st_size,
                "latency_ms": {"p50": float(np.median(lat)), "p99": float(np.percentile(lat, 99)), "max": float(lat.max())}}
