"""A software D435: a session's frames fed to librealsense as if a camera sent them.

`matlens record OUT --replay SESSION` builds an `rs.software_device` with a "Stereo Module"
(z16 depth, depth units 1 mm) and an "RGB Camera" (rgb8), and the recorder then takes its live
path on it: stream configuration, `rs.align`, the bounded queue, the writer thread, drop
counting and signals, exactly as with `--serial`. That is how the live path is tested without a
camera.

Decisions:
- Depth is fed unaligned, as a D435 gives it: sessions hold depth aligned to colour, so each
  frame is re-projected into a depth camera with the intrinsics and depth-to-colour extrinsic of
  the real D435 in ../shared/data (`realsense.unregister_depth`), at the colour stream's size;
  the recorder's `rs.align` brings it back. The round trip is not lossless: `rs.align` spreads
  each depth pixel over the colour pixels its footprint covers (the depth camera is coarser,
  fx 390 against 615) and keeps the nearest, so on D435-like noisy depth an aligned pixel takes
  a value of its neighbourhood, not always its own.
- Time: frames carry the session's log times as global-time stamps (host ms, as a D435 with
  global time on sends them), so the recording lies on the session's timeline (to a fraction of
  a microsecond: the SDK's stamps are doubles in ms).
- Pace: with `real_time` frames go out at their recorded pace, whether or not the recorder keeps
  up (it then drops, as with a camera); without it the next frame goes out when the recorder has
  taken the last one (`pace()`), so nothing is dropped, as with `--from-file`.
- Discovery: librealsense 2.59 holds a software device added to a context (`add_to`) only
  weakly and forgets it at once, so the recorder lists it beside the context's devices and
  hands it to the pipeline with `pipeline.set_device`; the serial check and `enable_device` are
  the live ones.
- `repeat` plays the session that many times end to end (time and frame numbers go on), for
  benchmarks longer than a short simulated session; repeated frames are prepared once.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np

from matlens.schemas.topics import COLOR, COLOR_INFO, DEPTH, image_topic
from matlens.stages.images import image_array

from matlens.flows.errors import SourceError
from matlens.flows.log.reader import LogReader
from matlens.flows.log.session import Session
from matlens.flows.log.summary import summarize
from matlens.flows.sources.realsense import d435_depth_camera, depth_unaligner

SERIAL = "000000000435"


class SoftwareD435:
    """The device and its feeder thread; `start()` after the pipeline has started streaming."""

    def __init__(self, rs, session: Path, real_time: bool = False, repeat: int = 1):
        self.rs, self.real_time, self.repeat = rs, real_time, repeat
        try:
            self.path = Session.open(session).mcap
            s = summarize(self.path)
        except Exception as exc:
            raise SourceError(f"--replay {session}: {exc}") from None
        counts = {c["topic"]: c["count"] for c in s["channels"]}
        self.colour_t, self.depth_t = image_topic(COLOR, counts), image_topic(DEPTH, counts)  # raw or compressed
        if not all(counts.get(t) for t in (self.colour_t, self.depth_t, COLOR_INFO)):
            raise SourceError(f"--replay {session}: the session lacks {COLOR}, {DEPTH} or {COLOR_INFO}, "
                              "so there is nothing to play as a camera.")
        self.frames = counts[self.colour_t] * repeat
        info = next(obj for _, obj in LogReader([self.path]).decoded([COLOR_INFO]))
        times = [m.log_time for m in LogReader([self.path]).messages([self.colour_t])]
        period = float(np.median(np.diff(times))) if len(times) > 1 else 1e9 / 30
        self.width, self.height, self.fps = int(info.width), int(info.height), max(1, int(round(1e9 / period)))
        self.span = times[-1] - times[0] + int(round(period))  # one pass, for repeats
        self.k_colour = np.asarray(info.k, np.float64).reshape(3, 3)
        self.k_depth, self.T_colour_depth = d435_depth_camera(self.width, self.height)
        self.stopped, self.done = threading.Event(), threading.Event()
        self._taken = threading.Semaphore(0)
        self.feeder_cpu_s = 0.0
        self._build(rs, info, session)

    def _build(self, rs, info, session) -> None:
        dev = self.device = rs.software_device()
        if dev.supports(rs.camera_info.name):
            dev.update_info(rs.camera_info.name, "Intel RealSense D435 (software)")
        else:
            dev.register_info(rs.camera_info.name, "Intel RealSense D435 (software)")
        dev.register_info(rs.camera_info.serial_number, SERIAL)
        dev.register_info(rs.camera_info.firmware_version, "software")
        self.depth_sensor, self.colour_sensor = dev.add_sensor("Stereo Module"), dev.add_sensor("RGB Camera")
        self.depth_sensor.add_read_only_option(rs.option.depth_units, 0.001)
        kd = self.k_depth
        self.depth_profile = self._stream(self.depth_sensor, rs.stream.depth, 0, rs.format.z16, 2,
                                          (kd[0, 0], kd[1, 1], kd[0, 2], kd[1, 2]), [0.0] * 5)
        kc = self.k_colour
        self.colour_profile = self._stream(self.colour_sensor, rs.stream.color, 1, rs.format.rgb8, 3,
                                           (kc[0, 0], kc[1, 1], kc[0, 2], kc[1, 2]), list(info.d)[:5] + [0.0] * (5 - len(info.d[:5])))
        e = rs.extrinsics()
        e.rotation = [float(x) for x in self.T_colour_depth[:3, :3].T.reshape(-1)]  # column-major
        e.translation = [float(x) for x in self.T_colour_depth[:3, 3]]
        self.depth_profile.register_extrinsics_to(self.colour_profile, e)
        dev.create_matcher(rs.matchers.dlr_c)
        self.source = f"replay of {self.path.resolve()}"

    def _stream(self, sensor, kind, uid, fmt, bpp, k, coeffs):
        rs = self.rs
        intr = rs.intrinsics()
        intr.width, intr.height = self.width, self.height
        intr.fx, intr.fy, intr.ppx, intr.ppy = (float(x) for x in k)
        intr.model, intr.coeffs = rs.distortion.brown_conrady, [float(c) for c in coeffs]
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid, vs.fmt, vs.bpp = kind, 0, uid, fmt, bpp
        vs.width, vs.height, vs.fps, vs.intrinsics = self.width, self.height, self.fps, intr
        return sensor.add_video_stream(vs).as_video_stream_profile()

    # the recorder's side
    def start(self) -> None:
        self._thread = threading.Thread(target=self._feed, name="matlens-software-d435", daemon=True)
        self._thread.start()

    def pace(self) -> None:
        """The recorder took a frameset: without real time, the next frame may go."""
        self._taken.release()

    def ended(self) -> bool:
        return self.done.is_set()

    def stop(self) -> None:
        self.stopped.set()
        self._taken.release()
        if getattr(self, "_thread", None) is not None:
            self._thread.join(timeout=10)

    # the camera's side
    def _prepared(self):
        """(log time, rgb, unaligned depth) of one pass over the session."""
        reader = LogReader([self.path])
        unalign = depth_unaligner(self.k_colour, (self.height, self.width), self.k_depth, self.T_colour_depth,
                                  (self.height, self.width))
        pending = {}
        for m, obj in reader.decoded([self.colour_t, self.depth_t]):
            f = pending.setdefault(m.log_time, {})
            f[m.topic] = image_array(obj)
            if len(f) == 2:
                del pending[m.log_time]
                raw = unalign(f[self.depth_t])
                yield m.log_time, np.ascontiguousarray(f[self.colour_t]), raw

    def _passes(self):
        if self.repeat == 1:
            yield from ((0, f) for f in self._prepared())
            return
        frames = list(self._prepared())
        for k in range(self.repeat):
            for f in frames:
                yield k, f

    def _feed(self) -> None:
        rs, cpu0 = self.rs, time.thread_time()
        try:
            wall0 = t0 = None
            for number, (k, (t, rgb, raw)) in enumerate(self._passes(), start=1):
                if self.stopped.is_set():
                    return
                t += k * self.span
                if self.real_time:
                    if t0 is None:
                        wall0, t0 = time.monotonic(), t
                    wait = wall0 + (t - t0) / 1e9 - time.monotonic()
                    if wait > 0:
                        self.stopped.wait(wait)
                elif number > 1:
                    self._taken.acquire(timeout=2.0)  # a frameset the syncer swallowed must not stall the replay
                for sensor, profile, pixels, bpp in ((self.depth_sensor, self.depth_profile, raw, 2),
                                                     (self.colour_sensor, self.colour_profile, rgb, 3)):
                    f = rs.software_video_frame()
                    f.pixels, f.stride, f.bpp = pixels, self.width * bpp, bpp
                    f.timestamp, f.domain, f.frame_number = t / 1e6, rs.timestamp_domain.global_time, number
                    f.profile = profile
                    if bpp == 2:
                        f.depth_units = 0.001
                    sensor.on_video_frame(f)
        finally:
            self.feeder_cpu_s = time.thread_time() - cpu0
            self.done.set()
