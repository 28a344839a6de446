"""ROS bags read in place with rosbags (pure Python, no ROS install): ROS 1 `.bag` files, ROS 2 bag
folders (`metadata.yaml` + sqlite3 `.db3` or `.mcap` files) and bare `.mcap` / `.db3` files.

A log is streamed, never held in memory. Opening it reads the selected topic once without decoding a
message (the header stamp is taken from each message's first bytes) and decodes the odometry topic,
whose messages are small. A frame is decoded when ingest asks for it, through a per-thread cursor that
walks the topic forward, so the consecutive frames of an ingest chunk cost one pass over their bytes.

Everything here takes and returns plain values; the layout module turns them into a DatasetSpec.
Problems raise DatasetError naming the log (and topic / message).
"""
from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from schemas.errors import DatasetError
from stages.io import rosmsgs

BAG_SUFFIXES = (".bag", ".mcap", ".db3")
ROS2_META = "metadata.yaml"
MAX_CURSORS = 2  # open logs kept per thread
MAX_SKIP = 64  # messages a cursor walks forward before it seeks instead


@dataclass(frozen=True)
class TopicSummary:
    topic: str
    msgtype: str
    count: int
    first_ns: int  # log (receive) times
    last_ns: int

    @property
    def rate_hz(self) -> float | None:
        span = (self.last_ns - self.first_ns) / 1e9
        return (self.count - 1) / span if self.count > 1 and span > 0 else None

    @property
    def role(self) -> str:
        """What the topic would give the pipeline: lidar | panorama | odometry | unsupported."""
        t = rosmsgs.normal_type(self.msgtype)
        if t == rosmsgs.ODOMETRY:
            return "odometry"
        return rosmsgs.SENSOR_TYPES.get(t, "unsupported")


@dataclass
class BagLog:
    """One topic of a log, indexed: what a DatasetSpec of the rosbag layout is made from."""
    path: Path  # the .bag / .mcap / .db3 file or the ROS 2 folder
    files: list[Path]  # every file the log is read from (manifest)
    topic: str
    msgtype: str
    modality: str
    log_ns: np.ndarray  # (N,) int64 receive time of each message of the topic, in bag order
    dup: np.ndarray  # (N,) int32: how many earlier messages of the topic share that receive time
    stamps: np.ndarray  # (N,) float64 seconds: header stamps, or receive times when a header is unset
    stamp_source: str  # "header" | "receive"
    odom_topic: str | None
    odometry: np.ndarray | None  # (N, 4, 4) odometry pose at each frame's time (child frame in odom)
    topics: list[TopicSummary]


# --------------------------------------------------------------------------------------------------
# which paths are logs


def is_bag_path(path: Path) -> bool:
    """A ROS 1 .bag, a bare .mcap / .db3, or a folder with a ROS 2 metadata.yaml or only .bag files."""
    path = Path(path)
    if path.is_file():
        return path.suffix.lower() in BAG_SUFFIXES
    if path.is_dir():
        if (path / ROS2_META).is_file():
            return True
        files = [p for p in path.iterdir() if p.is_file() and not p.name.startswith(".")]
        return bool(files) and all(p.suffix.lower() == ".bag" for p in files)
    return False


def log_files(path: Path) -> list[Path]:
    """The files a log is read from, sorted: what its cache key covers."""
    path = Path(path)
    if path.is_file():
        return [path]
    if (path / ROS2_META).is_file():
        data = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in (".db3", ".mcap"))
        return [path / ROS2_META] + data
    return sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() == ".bag")


def _reader_paths(path: Path) -> list[Path]:
    if path.is_dir() and not (path / ROS2_META).is_file():
        return log_files(path)  # a folder of ROS 1 bags (a split recording): read as one log
    return [path]


_HINTS = (("not indexed", "ROS 1 bag is not indexed (an interrupted recording?): run `rosbag reindex` on it"),
          ("File end magic is invalid", "MCAP file has no footer: truncated or not closed by its recorder "
                                        "(`mcap recover` can repair it)"),
          ("index looks damaged", "ROS 1 bag is truncated or its index is damaged (`rosbag reindex` can "
                                  "rebuild it)"),
          ("malformed", "sqlite3 storage is truncated or damaged (database disk image is malformed)"),
          ("seems to be empty", "the file is empty"),
          ("File magic is invalid", "not a ROS bag (unknown file signature)"))


def _problem(exc: BaseException) -> str:
    text = " ".join(str(a) for a in exc.args) or type(exc).__name__
    for needle, hint in _HINTS:
        if needle in text:
            return hint
    return f"unreadable ROS bag ({type(exc).__name__}: {text})"


def open_reader(path: Path):
    """An open rosbags AnyReader; any failure is a DatasetError naming the log."""
    from rosbags.highlevel import AnyReader

    path = Path(path)
    if not path.exists():
        raise DatasetError("log does not exist", where=path)
    try:
        reader = AnyReader(_reader_paths(path))
        reader.open()
    except DatasetError:
        raise
    except Exception as exc:  # rosbags, apsw, yaml, OSError: the log is at fault
        raise DatasetError(_problem(exc), where=path) from None
    return reader


def _is_ros1(reader) -> bool:
    return not reader.is2


# --------------------------------------------------------------------------------------------------
# inspect and choose a topic


def summarise(reader, path: Path, times: bool = True) -> list[TopicSummary]:
    """Per topic: type, count and first / last receive time. With times, one pass over the log's
    messages (counted, not decoded); without, the counts its index or metadata declare."""
    first: dict[str, int] = {}
    last: dict[str, int] = {}
    counts: dict[str, int] = {}
    infos = reader.topics
    if times:
        try:
            for conn, t, _ in reader.messages():
                counts[conn.topic] = counts.get(conn.topic, 0) + 1
                first.setdefault(conn.topic, t)
                last[conn.topic] = t
        except Exception as exc:
            raise DatasetError(_problem(exc), where=path) from None
    else:
        counts = {name: int(info.msgcount) for name, info in infos.items()}
    return [TopicSummary(topic, rosmsgs.normal_type(info.msgtype) or "(mixed types)", counts.get(topic, 0),
                         first.get(topic, 0), last.get(topic, 0)) for topic, info in sorted(infos.items())]


def inspect_log(path: Path) -> list[TopicSummary]:
    reader = open_reader(path)
    try:
        return summarise(reader, Path(path))
    finally:
        reader.close()


def describe_topics(topics: list[TopicSummary]) -> str:
    return "; ".join(f"{t.topic} ({t.msgtype}, {t.count} messages)" for t in topics)


def choose_topic(topics: list[TopicSummary], topic: str | None, path: Path) -> TopicSummary:
    by_name = {t.topic: t for t in topics}
    sensors = [t for t in topics if t.role in ("lidar", "panorama")]
    if topic is None:
        nonempty = [t for t in sensors if t.count > 0]
        if len(nonempty) == 1 or len(sensors) == 1:
            topic = (nonempty or sensors)[0].topic
            chosen = by_name[topic]
            if chosen.count == 0:
                raise DatasetError(f"topic {topic} ({chosen.msgtype}) has no messages", where=path)
            return chosen
        what = "no topic of a supported sensor type" if not sensors else "several sensor topics"
        listed = describe_topics(sensors or topics) or "the log has no topics"
        raise DatasetError(f"{what}; choose one with --topic: {listed}", where=path)
    if topic not in by_name:
        raise DatasetError(f"no topic {topic!r} in the log; topics: {describe_topics(topics) or 'none'}",
                           where=path)
    chosen = by_name[topic]
    if chosen.role not in ("lidar", "panorama"):
        supported = ", ".join(sorted(rosmsgs.SENSOR_TYPES))
        raise DatasetError(f"topic {topic} holds {chosen.msgtype}, not a supported sensor type ({supported})",
                           where=path)
    if chosen.count == 0:
        raise DatasetError(f"topic {topic} has no messages", where=path)
    return chosen


def choose_odometry(topics: list[TopicSummary], odom_topic: str | None, path: Path) -> TopicSummary | None:
    odoms = [t for t in topics if t.role == "odometry" and t.count > 0]
    if odom_topic is None:
        return odoms[0] if len(odoms) == 1 else None  # several: the user says which
    match = [t for t in topics if t.topic == odom_topic]
    if not match:
        raise DatasetError(f"no odometry topic {odom_topic!r} in the log; odometry topics: "
                           f"{describe_topics(odoms) or 'none'}", where=path)
    if match[0].role != "odometry":
        raise DatasetError(f"topic {odom_topic} holds {match[0].msgtype}, not nav_msgs/msg/Odometry", where=path)
    if match[0].count == 0:
        raise DatasetError(f"odometry topic {odom_topic} has no messages", where=path)
    return match[0]


# --------------------------------------------------------------------------------------------------
# open one topic


def _connections(reader, topic: str) -> list:
    return [c for c in reader.connections if c.topic == topic]


def open_log(path: Path, topic: str | None = None, odom_topic: str | None = None) -> BagLog:
    """Index the sensor topic (receive times, header stamps) and read the odometry topic of a log."""
    path = Path(path)
    reader = open_reader(path)
    try:
        topics = summarise(reader, path, times=False)
        chosen = choose_topic(topics, topic, path)
        odom = choose_odometry(topics, odom_topic, path)
        ros1 = _is_ros1(reader)
        log_ns, header_ns = [], []
        try:
            for _, t, raw in reader.messages(connections=_connections(reader, chosen.topic)):
                log_ns.append(t)
                header_ns.append(rosmsgs.header_stamp_ns(raw, ros1))
        except ValueError as exc:
            raise DatasetError(f"topic {chosen.topic} message {len(log_ns)}: {exc}", where=path) from None
        except Exception as exc:
            raise DatasetError(f"topic {chosen.topic} message {len(log_ns)}: {_problem(exc)}",
                               where=path) from None
        if not log_ns:
            raise DatasetError(f"topic {chosen.topic} has no messages", where=path)
        odo_ns = odo_hdr = odo_pose = None
        if odom is not None:
            odo_ns, odo_hdr, odo_pose = _read_odometry(reader, odom.topic, path)
    finally:
        reader.close()
    log_ns = np.asarray(log_ns, dtype=np.int64)
    header_ns = np.asarray(header_ns, dtype=np.int64)
    # header stamps when every message (and every odometry message) has one, else receive times for all
    use_header = bool(np.all(header_ns > 0)) and (odo_hdr is None or bool(np.all(odo_hdr > 0)))
    stamps_ns = header_ns if use_header else log_ns
    odometry = None
    if odom is not None:
        odo_t = (odo_hdr if use_header else odo_ns).astype(np.float64) / 1e9
        odometry = rosmsgs.interpolate_poses(odo_t, odo_pose, stamps_ns.astype(np.float64) / 1e9)
    return BagLog(path=path, files=log_files(path), topic=chosen.topic, msgtype=chosen.msgtype,
                  modality=chosen.role, log_ns=log_ns, dup=_duplicates(log_ns),
                  stamps=stamps_ns.astype(np.float64) / 1e9, stamp_source="header" if use_header else "receive",
                  odom_topic=odom.topic if odom is not None else None, odometry=odometry, topics=topics)


def _duplicates(log_ns: np.ndarray) -> np.ndarray:
    """For each message, how many earlier ones share its receive time (the log's order is by time)."""
    dup = np.zeros(len(log_ns), dtype=np.int32)
    for i in range(1, len(log_ns)):
        if log_ns[i] == log_ns[i - 1]:
            dup[i] = dup[i - 1] + 1
    return dup


def _read_odometry(reader, topic: str, path: Path):
    ros1 = _is_ros1(reader)
    ns, hdr, poses = [], [], []
    try:
        for conn, t, raw in reader.messages(connections=_connections(reader, topic)):
            msg = reader.deserialize(raw, conn.msgtype)
            ns.append(t)
            hdr.append(rosmsgs.header_stamp_ns(raw, ros1))
            poses.append(rosmsgs.odometry_pose(msg))
    except ValueError as exc:
        raise DatasetError(f"odometry topic {topic} message {len(ns)}: {exc}", where=path) from None
    except Exception as exc:
        raise DatasetError(f"odometry topic {topic} message {len(ns)}: {_problem(exc)}", where=path) from None
    return np.asarray(ns, dtype=np.int64), np.asarray(hdr, dtype=np.int64), np.stack(poses)


# --------------------------------------------------------------------------------------------------
# read frames


def _signature(path: Path) -> tuple:
    sig = []
    for f in log_files(path):
        st = f.stat()
        sig.append((str(f), st.st_size, st.st_mtime_ns))
    return tuple(sig)


class _Cursor:
    """An open log and a generator over one topic, positioned after message `pos`."""

    def __init__(self, path: Path, topic: str):
        self.path, self.topic = path, topic
        self.reader = open_reader(path)
        self.conns = _connections(self.reader, topic)
        if not self.conns:
            self.reader.close()
            raise DatasetError(f"no topic {topic!r} in the log (has it been rewritten?)", where=path)
        self.gen = None
        self.pos = -1

    def raw(self, k: int, log_ns: int, dup: int):
        """(connection, raw bytes) of message k of the topic, received at log_ns (dup-th with that time)."""
        if self.gen is None or not self.pos < k <= self.pos + MAX_SKIP:
            self.gen = self.reader.messages(connections=self.conns, start=int(log_ns))
            self.pos = k - dup - 1
        while True:
            try:
                conn, t, data = next(self.gen)
            except StopIteration:
                self.gen = None
                raise DatasetError(f"topic {self.topic} ends before message {k} (log changed?)",
                                   where=self.path) from None
            self.pos += 1
            if self.pos == k:
                if t != log_ns:
                    self.gen = None
                    raise DatasetError(f"topic {self.topic} message {k}: received at {t} ns, indexed at "
                                       f"{log_ns} ns (log changed?)", where=self.path)
                return conn, data

    def close(self) -> None:
        self.gen = None
        self.reader.close()


_local = threading.local()


def _cursor(path: Path, topic: str) -> _Cursor:
    cache = getattr(_local, "cursors", None)
    if cache is None:
        cache = _local.cursors = OrderedDict()
    key = (str(path), topic, _signature(path))
    cur = cache.pop(key, None)
    if cur is None:
        cur = _Cursor(path, topic)
    cache[key] = cur
    while len(cache) > MAX_CURSORS:
        cache.popitem(last=False)[1].close()
    return cur


def read_frame(path: Path, topic: str, k: int, log_ns: int, dup: int = 0) -> np.ndarray:
    """Message k of `topic`, decoded: lidar -> (M, 3) float32 finite points; panorama -> (H, W, 3) uint8."""
    path = Path(path)
    try:
        cur = _cursor(path, topic)
        conn, raw = cur.raw(k, log_ns, dup)
    except DatasetError:
        raise
    except OSError as exc:
        raise DatasetError(f"cannot read log: {exc.strerror or exc}", where=path) from None
    except Exception as exc:
        _local.cursors = None  # a reader that failed mid-stream is not reused
        raise DatasetError(f"topic {topic} message {k}: {_problem(exc)}", where=path) from None
    msgtype = rosmsgs.normal_type(conn.msgtype)
    decode = rosmsgs.DECODERS.get(msgtype)
    if decode is None:
        raise DatasetError(f"topic {topic} message {k}: type {conn.msgtype} is not supported", where=path)
    try:
        return decode(cur.reader.deserialize(raw, conn.msgtype))
    except Exception as exc:  # a corrupt message is that message's fault
        text = str(exc) if isinstance(exc, ValueError) else f"undecodable ({type(exc).__name__}: {exc})"
        raise DatasetError(f"topic {topic} message {k}: {text}", where=path) from None


def close_cursors() -> None:
    for cur in (getattr(_local, "cursors", None) or {}).values():
        cur.close()
    _local.cursors = None
