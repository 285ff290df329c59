"""Longer RealSense SDK bags for tests, made from the real one-frame D435 recording.

The real bag's static topics are copied as they are; its image and metadata messages are
repeated `n` times, each repetition 1/3 s later (header stamps, bag times and the timestamp
and frame-counter metadata shifted alike), so librealsense plays it as a steady camera."""

from __future__ import annotations

from pathlib import Path



from tests.conftest import REAL_BAG  # the fixture in tests/data
PERIOD_NS = 333_333_333


def repeated_bag(dst: Path, n: int) -> Path:
    from rosbags.rosbag1 import Reader, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    with Reader(REAL_BAG) as r, Writer(dst) as w:
        out = {c.id: w.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest) for c in r.connections}
        msgs = list(r.messages())
        for c, t, raw in msgs:
            if "/image/" not in c.topic:
                w.write(out[c.id], t, raw)
        frames = [(c, t, raw) for c, t, raw in msgs if "/image/" in c.topic]
        for k in range(n):
            for c, t, raw in frames:
                w.write(out[c.id], t + k * PERIOD_NS, store.serialize_ros1(_shifted(store, c, raw, k), c.msgtype))
    return dst


def _shifted(store, c, raw, k):
    msg = store.deserialize_ros1(raw, c.msgtype)
    step = 2 * k if "Depth" in c.topic else k  # two depth frames per colour frame, as in the real bag
    dt = k * PERIOD_NS
    if c.topic.endswith("/image/data"):
        msg.header.seq += step
        ns = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec + dt
        msg.header.stamp = type(msg.header.stamp)(sec=ns // 10**9, nanosec=ns % 10**9)
        return msg
    shift = {"Frame Counter": lambda v: str(int(v) + step),
             "Frame Timestamp": lambda v: str(int(v) + dt // 1000), "Sensor Timestamp": lambda v: str(int(v) + dt // 1000),
             "Time Of Arrival": lambda v: str(int(v) + dt // 10**6), "Backend Timestamp": lambda v: str(int(v) + dt // 10**6),
             "system_time": lambda v: f"{float(v) + dt / 1e6:.6f}"}
    fn = shift.get(msg.key)
    return type(msg)(key=msg.key, value=fn(msg.value)) if fn else msg
