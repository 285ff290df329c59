"""ROS logs that are not ros2 MCAP (ROS 1 `.bag`, rosbag2 folders and `.db3` files, MCAP files
rosbags reads) as matlens reads them: every channel as CDR bytes with its ROS 2 schema text,
through rosbags. `info` and `view` read such a log as a temporary MCAP made this way, so they
show it with the same tables and recordings as a native one; `import` copies channels with the
same conversion."""

from __future__ import annotations

import tempfile
from pathlib import Path

from matlens.schemas import REGISTRY
from matlens.schemas.topics import QOS_DEFAULT, QOS_LATCHED, TF_STATIC

from matlens.flows.errors import LogError
from matlens.flows.log.writer import LogWriter

BAG_SUFFIXES = (".bag", ".db3")


def is_ros_log(path: Path) -> bool:
    """A ROS 1 bag, a rosbag2 `.db3`, or a rosbag2 folder (its metadata.yaml), not a session."""
    path = Path(path)
    if path.is_file():
        return path.suffix in BAG_SUFFIXES
    return path.is_dir() and (path / "metadata.yaml").is_file()


def open_reader(src: Path):
    """rosbags' AnyReader over `src`, opened; ROS 2 Humble's types for files that carry none."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    src = Path(src)
    if src.is_file() and src.suffix == ".db3" and (src.parent / "metadata.yaml").is_file():
        src = src.parent  # rosbags opens a rosbag2 by its folder
    try:
        reader = AnyReader([src], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as exc:
        raise LogError(f"{src} cannot be read as a ROS bag ({type(exc).__name__}: {exc}).") from None
    return reader


class Converter:
    """Channel by channel, what a ros2 MCAP needs: schema text, QoS, CDR bytes."""

    def __init__(self, reader):
        self.reader = reader
        self.ros2 = reader.typestore
        if not reader.is2:  # the bag's own types, with ROS 2's Header (no seq), as rosbags-convert does
            from rosbags.typesys import Stores, get_typestore

            self.ros2 = get_typestore(Stores.EMPTY)
            self.ros2.register({**reader.typestore.fielddefs,
                                "std_msgs/msg/Header": get_typestore(Stores.ROS2_HUMBLE).fielddefs["std_msgs/msg/Header"]})

    def schema_text(self, conn) -> str:
        """matlens' own text for a type it knows (ROS 2 field names), else rosbags' ROS 2 rendering."""
        if conn.msgtype in REGISTRY:
            return REGISTRY.schema_text(conn.msgtype)
        return self.ros2.generate_msgdef(conn.msgtype, ros_version=2)[0]

    def qos(self, conn) -> str:
        latched = conn.topic == TF_STATIC or bool(getattr(conn.ext, "latching", 0))
        return QOS_LATCHED if latched else QOS_DEFAULT

    def cdr(self, conn, raw) -> bytes:
        return bytes(raw if self.reader.is2 else self.ros2.ros1_to_cdr(raw, conn.msgtype))

    def channel(self, w: LogWriter, conn) -> None:
        w.channel(conn.topic, conn.msgtype, self.schema_text(conn), {"offered_qos_profiles": self.qos(conn)})


def to_mcap(src: Path, dst: Path) -> int:
    """Every message of a ROS log into a ros2 MCAP at `dst`, at its receive time; the count."""
    reader = open_reader(src)
    n = 0
    try:
        conv = Converter(reader)
        with LogWriter(dst) as w:
            for conn in reader.connections:
                conv.channel(w, conn)
            for conn, t, raw in reader.messages():
                w.write(conn.topic, conn.msgtype, conv.cdr(conn, raw), t, t)
                n += 1
    finally:
        reader.close()
    return n


_TEMP: list[tempfile.TemporaryDirectory] = []


def as_mcap(src: Path) -> Path:
    """A temporary MCAP of a ROS log, removed when the process ends."""
    tmp = tempfile.TemporaryDirectory(prefix="matlens-bag-")
    _TEMP.append(tmp)
    dst = Path(tmp.name) / (Path(src).stem + ".mcap")
    to_mcap(Path(src), dst)
    return dst
