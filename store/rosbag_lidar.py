"""`sensor_msgs/PointCloud2` clouds from ROS 1 `.bag` files and ROS 2 bags (sqlite3 or MCAP), read
without a ROS install: `rosbags` opens and deserialises the bag, `pointcloud2` turns a message into
a numpy structured array (both maintained, MIT / Apache-2.0). store.lidar_import makes sweeps of them.
"""
from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pointcloud2
from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import ReaderError as Ros1ReaderError
from rosbags.rosbag2 import ReaderError as Ros2ReaderError
from rosbags.typesys import Stores, get_typestore

__all__ = ["BagError", "BagCloud", "bag_clouds", "bag_topics"]

POINTCLOUD2 = ("sensor_msgs/msg/PointCloud2", "sensor_msgs/PointCloud2")


class BagError(ValueError):
    """A bag that cannot be read, or that has no such topic (the message names the bag)."""


@dataclass
class BagCloud:
    """One message: its header stamp (s), receive time (s) and points as a structured array."""

    stamp: float
    log_time: float
    points: np.ndarray


def _open(path: Path) -> AnyReader:
    if not path.exists():
        raise BagError(f"{path}: no such bag (a ROS 1 .bag file or a ROS 2 bag folder)")
    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except (Ros1ReaderError, Ros2ReaderError, OSError, ValueError, KeyError) as exc:
        raise BagError(f"{path}: not a readable ROS bag ({type(exc).__name__}: {exc})") from None
    return reader


def bag_topics(path: str | Path) -> dict[str, str]:
    """topic -> message type of every connection in the bag."""
    reader = _open(Path(path))
    try:
        return {c.topic: c.msgtype for c in reader.connections}
    finally:
        reader.close()


def bag_clouds(path: str | Path, topic: str) -> Iterator[BagCloud]:
    """The PointCloud2 messages of `topic`, in the bag's time order."""
    p = Path(path)
    reader = _open(p)
    try:
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:
            listing = ", ".join(f"{c.topic} ({c.msgtype})" for c in reader.connections) or "none"
            raise BagError(f"{p}: no topic {topic!r}; the bag has: {listing}")
        bad = [c.msgtype for c in conns if c.msgtype not in POINTCLOUD2]
        if bad:
            raise BagError(f"{p}: topic {topic!r} carries {bad[0]}, not sensor_msgs/PointCloud2")
        for conn, log_ns, raw in reader.messages(connections=conns):
            msg: Any = reader.deserialize(raw, conn.msgtype)
            st = msg.header.stamp
            if hasattr(st, "nanosec"):   # ROS 2 builtin_interfaces/Time
                stamp = float(st.sec) + 1e-9 * float(st.nanosec)
            else:                        # ROS 1 time
                stamp = float(st.secs) + 1e-9 * float(st.nsecs)
            try:
                pts = pointcloud2.read_points(msg)
            except (ValueError, KeyError, TypeError) as exc:
                raise BagError(f"{p}: a {topic} message at {stamp:.6f} s cannot be decoded ({exc})") from None
            yield BagCloud(stamp, log_ns * 1e-9, pts)
    finally:
        reader.close()
