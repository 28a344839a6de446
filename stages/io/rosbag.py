"""The ROS bag layout: a ROS 1 `.bag` (or a folder of them), a ROS 2 bag folder (`metadata.yaml` with
sqlite3 `.db3` or `.mcap` files) or a bare `.mcap` / `.db3` file; one frame per message of one topic.

Frame k of topic T in log L has the source `L#T#k` (k counts the topic's messages in the log, before
any thinning). The dataset's odometry is nav_msgs/Odometry interpolated at each frame's time; it has no
ground-truth poses. Streaming and decoding live in bagstream.
"""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from schemas.errors import DatasetError
from stages.io import bagstream
from stages.io.spec import DatasetSpec, FrameRecord

log = logging.getLogger("tfvpr")
is_bag_path = bagstream.is_bag_path


@dataclass(frozen=True)
class BagFrame(FrameRecord):
    """A frame of a bag: which message of the topic (k) and when the log received it (to find it)."""
    k: int = 0
    log_ns: int = 0
    dup: int = 0  # earlier messages of the topic received at the same log_ns


def open_rosbag(path: Path, topic: str | None = None, odom_topic: str | None = None) -> DatasetSpec:
    path = Path(path)
    bag = bagstream.open_log(path, topic or None, odom_topic or None)
    if not topic:
        log.info("%s: using topic %s (%s, %d messages), the log's only sensor topic", path, bag.topic,
                 bag.msgtype, len(bag.log_ns))
    odoms = [t.topic for t in bag.topics if t.role == "odometry" and t.count > 0]
    if bag.odom_topic:
        log.info("%s: odometry from %s (%s stamps)", path, bag.odom_topic, bag.stamp_source)
    elif len(odoms) > 1:
        log.warning("%s: %d odometry topics (%s): none used; choose one with --odom-topic", path, len(odoms),
                    ", ".join(odoms))
    name = path.name
    frames = [BagFrame(source=f"{name}#{bag.topic}#{k}", run=0, k=k, log_ns=int(t), dup=int(d))
              for k, (t, d) in enumerate(zip(bag.log_ns, bag.dup))]
    root = path.parent
    side = [f.relative_to(root).as_posix() for f in bag.files]
    sensor = {"topic": bag.topic, "msgtype": bag.msgtype, "odom_topic": bag.odom_topic or "",
              "stamps": bag.stamp_source, "log": name}
    return DatasetSpec(root=root, name=path.stem if path.is_file() else name, modality=bag.modality,
                       layout="rosbag", frames=frames, poses=None, timestamps=bag.stamps, inline_points=None,
                       side_files=side, sensor=sensor, odometry=bag.odometry)


def load_bag_frame(spec: DatasetSpec, i: int) -> np.ndarray:
    rec = spec.frames[i]
    return bagstream.read_frame(spec.root / spec.sensor["log"], spec.sensor["topic"], rec.k, rec.log_ns, rec.dup)


def bag_manifest(spec: DatasetSpec) -> list[tuple[str, int, int]]:
    """The log's files (name, size, mtime_ns) and one entry naming the topics read: the ingest key covers
    both, so another topic of the same log is another dataset."""
    manifest = []
    for name in sorted(spec.side_files):
        try:
            st = os.stat(spec.root / name)
        except OSError as e:
            raise DatasetError(f"input file vanished or unreadable: {e.strerror}", where=spec.root / name) from None
        manifest.append((name, int(st.st_size), int(st.st_mtime_ns)))
    topics = f"{spec.sensor['log']}#topic={spec.sensor['topic']}#odometry={spec.sensor['odom_topic']}"
    return manifest + [(topics, 0, 0)]
