"""Bag reading and playback timing for ``ros2 run armpose_ros replay`` (no rclpy here).

Bags are rosbag2 folders (``metadata.yaml`` + mcap or sqlite3 storage) or a bare ``.mcap`` /
``.db3`` file, read with the ``rosbags`` library.  Messages are never deserialized on the
way through: the replay publishes the stored CDR bytes as they are.

Everything that can be wrong with a bag is found before playback starts and raised as
:class:`BagError` with a message that says what and how to fix it: a missing or unreadable
``metadata.yaml``, a truncated or damaged storage file (a recorder killed before it closed
the file), no image topic, a message type that is not installed.  A bag that turns out to be
damaged in the middle raises :class:`BagError` from :meth:`Bag.messages` at that point.

Timing follows ``ros2 bag play``: message ``k`` with bag time ``t_k`` goes out at wall time
``t_play + (t_k - t_first) / rate``, where ``t_first`` is the bag start plus the start offset.
:class:`PlaybackClock` holds that mapping (and its inverse, the bag time "now", which the
``/clock`` topic publishes).
"""
from __future__ import annotations

import importlib
import re
import sqlite3
import struct
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
MCAP_MAGIC = b"\x89MCAP0\r\n"
_HEADER_FIRST = re.compile(r"^\s*(std_msgs/(msg/)?)?Header\s+header\s*$")


class BagError(RuntimeError):
    """The bag cannot be replayed as asked; the message says why and what to do."""


def _rosbags():
    try:
        from rosbags.rosbag2 import Reader
        return Reader
    except ImportError as e:  # pragma: no cover - rosbags is a dependency
        raise BagError("the replay tool needs the 'rosbags' package: pip install rosbags==0.11.9") from e


@dataclass
class TopicInfo:
    name: str
    msgtype: str
    count: int
    qos: list = field(default_factory=list)  # rosbags Qos tuples as recorded
    header_first: bool = False  # the message starts with a std_msgs/Header (its stamp can be shifted)


@dataclass
class BagInfo:
    path: Path
    storage: str  # mcap | sqlite3
    start_ns: int
    end_ns: int
    count: int
    topics: dict[str, TopicInfo]
    files: list[Path]

    @property
    def duration_s(self) -> float:
        return max(0, self.end_ns - self.start_ns) * 1e-9

    def image_topics(self) -> list[str]:
        return [t.name for t in self.topics.values() if t.msgtype in IMAGE_TYPES]

    def summary(self) -> str:
        lines = [f"bag {self.path} ({self.storage}): {self.count} messages, {self.duration_s:.2f} s"]
        for t in sorted(self.topics.values(), key=lambda x: x.name):
            lines.append(f"  {t.name:40s} {t.msgtype:36s} {t.count:8d}")
        return "\n".join(lines)


def _storage_files(path: Path) -> list[Path]:
    if path.is_file():
        return [path]
    import yaml

    meta = path / "metadata.yaml"
    try:
        d = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
        rel = d.get("relative_file_paths") or []
    except (OSError, yaml.YAMLError, KeyError, TypeError) as e:
        raise BagError(f"{meta} is unreadable ({e}); a rosbag2 folder needs the metadata.yaml that "
                       "'ros2 bag record' writes (if only the storage file is left, run 'ros2 bag reindex')") from e
    return [path / r for r in rel]


def _check_storage_file(f: Path) -> None:
    """Find a truncated or damaged storage file before rosbags trips over it."""
    if not f.exists():
        raise BagError(f"storage file {f} named in metadata.yaml is missing")
    size = f.stat().st_size
    if f.suffix == ".mcap":
        with f.open("rb") as fh:
            head = fh.read(8)
            if size >= 16:
                fh.seek(size - 8)
            tail = fh.read(8)
        if head != MCAP_MAGIC:
            raise BagError(f"{f} is not an MCAP file (bad magic bytes)")
        if size < 16 or tail != MCAP_MAGIC:
            raise BagError(f"{f} is truncated: the MCAP file ends after {size} bytes without its footer (the "
                           "recorder was probably killed before closing the bag); recover what is left with "
                           "'mcap recover' or re-record it")
    elif f.suffix == ".db3":
        with f.open("rb") as fh:
            head = fh.read(100)
        if len(head) < 100 or not head.startswith(b"SQLite format 3\x00"):
            raise BagError(f"{f} is truncated or not an sqlite3 file ({size} bytes, no sqlite3 header)")
        page = struct.unpack(">H", head[16:18])[0]
        page = 65536 if page == 1 else page
        pages, change, valid_for = (struct.unpack(">I", head[k:k + 4])[0] for k in (28, 24, 92))
        wal = f.with_name(f.name + "-wal")
        if pages and change == valid_for and not wal.exists() and size < page * pages:
            raise BagError(f"{f} is truncated: {size} bytes, but its header says {page * pages} "
                           f"({pages} pages of {page}); re-record the bag or restore it from a copy")
        try:
            con = sqlite3.connect(f"file:{f}?mode=ro", uri=True)
            try:
                con.execute("SELECT count(*) FROM messages").fetchone()
                if not (pages and change == valid_for):  # no usable size in the header: check the pages
                    ok = con.execute("PRAGMA quick_check").fetchone()[0]
                    if ok != "ok":
                        raise sqlite3.DatabaseError(ok)
            finally:
                con.close()
        except sqlite3.DatabaseError as e:
            raise BagError(f"{f} is truncated or damaged: sqlite3 says '{e}'; re-record the bag or restore it "
                           "from a copy") from e


def bag_info(path) -> BagInfo:
    """Open and check a bag (folder or storage file); raises :class:`BagError` with the reason."""
    path = Path(path)
    if not path.exists():
        raise BagError(f"bag {path} does not exist")
    if path.is_dir() and not (path / "metadata.yaml").exists():
        hint = [p.name for p in path.iterdir() if p.suffix in (".mcap", ".db3")]
        raise BagError(f"{path} has no metadata.yaml, so it is not a rosbag2 bag"
                       + (f" (it holds {', '.join(hint)}: pass that file, or run 'ros2 bag reindex')" if hint else ""))
    if path.is_file() and path.suffix not in (".mcap", ".db3"):
        raise BagError(f"{path} is neither a rosbag2 folder nor an .mcap / .db3 file")
    files = _storage_files(path)
    for f in files:
        _check_storage_file(f)
    Reader = _rosbags()
    reader = Reader(path)
    try:
        reader.open()
    except Exception as e:  # rosbags raises several types; all mean the bag is unusable
        raise BagError(f"bag {path} cannot be opened: {type(e).__name__}: {e} (truncated or damaged bag?)") from e
    try:
        topics: dict[str, TopicInfo] = {}
        for name, ti in reader.topics.items():
            if ti.msgtype is None:
                raise BagError(f"topic {name} has several message types in {path}; the replay needs one per topic")
            qos = []
            for c in ti.connections:
                qos.extend(getattr(c.ext, "offered_qos_profiles", []) or [])
            defn = ti.msgdef.data if ti.msgdef is not None else ""
            first = next((ln for ln in defn.splitlines() if ln.strip() and not ln.strip().startswith("#")), "")
            topics[name] = TopicInfo(name, ti.msgtype, ti.msgcount, qos, bool(_HEADER_FIRST.match(first))
                                     or _typestore_header_first(ti.msgtype))
        storage = "mcap" if any(f.suffix == ".mcap" for f in files) else "sqlite3"
        info = BagInfo(path, storage, int(reader.start_time), int(reader.end_time), int(reader.message_count),
                       topics, files)
        if info.count and info.end_ns < info.start_ns:
            raise BagError(f"bag {path} has an invalid time range")
        return info
    finally:
        reader.close()


def _typestore_header_first(msgtype: str) -> bool:
    try:
        from rosbags.typesys import Stores, get_typestore
        fields = get_typestore(Stores.ROS2_JAZZY).get_msgdef(msgtype).fields
        return bool(fields) and fields[0][0] == "header" and fields[0][1][1] == "std_msgs/msg/Header"
    except Exception:
        return False


# --- selection, remapping and types ----------------------------------------------------------
def parse_remaps(remaps) -> dict[str, str]:
    """``["old:=new", ...]`` -> ``{old: new}``; names without a leading '/' are made absolute."""
    out = {}
    for r in remaps or []:
        if ":=" not in r:
            raise BagError(f"remap '{r}' is not of the form old:=new")
        a, b = (s.strip() for s in r.split(":=", 1))
        if not a or not b:
            raise BagError(f"remap '{r}' has an empty side")
        out["/" + a.lstrip("/")] = "/" + b.lstrip("/")
    return out


def select_topics(info: BagInfo, topics=None, require_image: bool = True) -> list[TopicInfo]:
    """The topics to play: all, or the listed ones (each must be in the bag)."""
    if topics:
        want = ["/" + t.lstrip("/") for t in topics]
        missing = [t for t in want if t not in info.topics]
        if missing:
            raise BagError(f"topic(s) {', '.join(missing)} not in bag {info.path}; it has "
                           f"{', '.join(sorted(info.topics)) or 'no topics'}")
        sel = [info.topics[t] for t in want]
    else:
        sel = list(info.topics.values())
    if require_image and not any(t.msgtype in IMAGE_TYPES for t in sel):
        what = "the selected topics" if topics else f"bag {info.path}"
        raise BagError(f"{what} contain no image topic (sensor_msgs/msg/Image); the estimator needs camera images. "
                       f"Topics: {', '.join(f'{t.name} [{t.msgtype}]' for t in sel) or 'none'}"
                       + ("" if topics else ". Pass --allow-no-image to replay it anyway"))
    return sel


def message_class(msgtype: str):
    """The installed rclpy message class of ``pkg/msg/Name``; :class:`BagError` if it is not installed."""
    parts = msgtype.split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or not all(parts):
        raise BagError(f"'{msgtype}' is not a ROS 2 message type name (pkg/msg/Name)")
    pkg, kind, name = parts
    try:
        mod = importlib.import_module(f"{pkg}.{kind}")
        cls = getattr(mod, name)
    except (ImportError, AttributeError) as e:
        raise BagError(f"unknown message type {msgtype}: its interface package '{pkg}' is not installed (no Python "
                       f"module {pkg}.{kind}.{name}); install the package that defines it, or leave the topic "
                       "out with --topics") from e
    return cls


# --- messages -------------------------------------------------------------------------------
@dataclass
class BagMessage:
    topic: str
    msgtype: str
    t_ns: int  # bag (receive) time
    data: bytes  # CDR as stored


class Bag:
    """Messages of a checked bag in time order, raw."""

    def __init__(self, path, info: BagInfo | None = None):
        self.path = Path(path)
        self.info = info if info is not None else bag_info(self.path)

    def messages(self, topics=None, start_ns: int | None = None, stop_ns: int | None = None) -> Iterator[BagMessage]:
        Reader = _rosbags()
        names = set(topics) if topics else None
        n, last = 0, None
        with Reader(self.path) as reader:
            conns = [c for c in reader.connections if names is None or c.topic in names]
            it = reader.messages(connections=conns, start=start_ns, stop=stop_ns)
            while True:
                try:
                    c, t, raw = next(it)
                except StopIteration:
                    return
                except Exception as e:
                    at = f" after {n} messages (bag time {last * 1e-9:.3f} s)" if last is not None else ""
                    raise BagError(f"bag {self.path} is damaged{at}: {type(e).__name__}: {e}") from e
                n, last = n + 1, t
                yield BagMessage(c.topic, c.msgtype, int(t), bytes(raw))


# --- CDR helpers --------------------------------------------------------------------------------
def header_stamp_ns(data: bytes) -> int:
    """``header.stamp`` (ns) of a CDR message that starts with a std_msgs/Header."""
    sec, nsec = _unpack_stamp(data)
    return sec * 1_000_000_000 + nsec


def _unpack_stamp(data: bytes) -> tuple[int, int]:
    if len(data) < 12:
        raise ValueError("message too short for a header")
    fmt = "<iI" if data[1] in (1, 3) else ">iI"  # CDR_LE / PL_CDR_LE, else big endian
    return struct.unpack_from(fmt, data, 4)


def shift_header_stamp(data: bytes, offset_ns: int) -> bytes:
    """The message with ``header.stamp`` moved by ``offset_ns`` (the rest of the bytes unchanged)."""
    if not offset_ns:
        return data
    fmt = "<iI" if data[1] in (1, 3) else ">iI"
    sec, nsec = struct.unpack_from(fmt, data, 4)
    if sec == 0 and nsec == 0:  # an unset stamp stays unset
        return data
    total = sec * 1_000_000_000 + nsec + int(offset_ns)
    out = bytearray(data)
    struct.pack_into(fmt, out, 4, *divmod(total, 1_000_000_000))
    return bytes(out)


# --- timing ---------------------------------------------------------------------------------------
class PlaybackClock:
    """Bag time <-> wall (monotonic) time for one playback at ``rate``."""

    def __init__(self, rate: float = 1.0, monotonic=time.monotonic):
        if not rate > 0:
            raise BagError(f"--rate must be > 0, got {rate}")
        self.rate = float(rate)
        self._mono = monotonic
        self.bag0_ns: int | None = None
        self.wall0: float | None = None

    def start(self, bag0_ns: int, wall0: float | None = None) -> None:
        self.bag0_ns = int(bag0_ns)
        self.wall0 = self._mono() if wall0 is None else float(wall0)

    @property
    def started(self) -> bool:
        return self.bag0_ns is not None

    def wall_for(self, bag_ns: int) -> float:
        """When (monotonic s) the message with bag time ``bag_ns`` is due."""
        return self.wall0 + (bag_ns - self.bag0_ns) * 1e-9 / self.rate

    def bag_now_ns(self, wall: float | None = None) -> int:
        """The bag time that corresponds to now (what /clock publishes)."""
        if self.bag0_ns is None:
            raise RuntimeError("clock not started")
        w = self._mono() if wall is None else wall
        return self.bag0_ns + int(round((w - self.wall0) * self.rate * 1e9))


def sleep_until(wall: float, stop=None, monotonic=time.monotonic, max_step: float = 0.05) -> bool:
    """Sleep until monotonic ``wall``; False if ``stop`` (a threading.Event) was set meanwhile."""
    while True:
        if stop is not None and stop.is_set():
            return False
        left = wall - monotonic()
        if left <= 0:
            return True
        time.sleep(min(left, max_step))


def image_period_ns(info: BagInfo) -> int:
    """The mean gap between messages of the busiest image topic (1 ms if there is none)."""
    imgs = [t for t in info.topics.values() if t.msgtype in IMAGE_TYPES and t.count > 1]
    if not imgs or info.duration_s <= 0:
        return 1_000_000
    n = max(t.count for t in imgs)
    return max(1, int((info.end_ns - info.start_ns) / (n - 1)))


# --- writing (the scenario generator and the recorder) -------------------------------------------
def qos_profile(reliable: bool = True, transient_local: bool = False, depth: int = 10):
    """A rosbags Qos tuple (for offered_qos_profiles in metadata.yaml)."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    zero = QosTime(0, 0)
    return Qos(QosHistory.KEEP_LAST, depth, QosReliability.RELIABLE if reliable else QosReliability.BEST_EFFORT,
               QosDurability.TRANSIENT_LOCAL if transient_local else QosDurability.VOLATILE, zero, zero,
               QosLiveliness.AUTOMATIC, zero, False)


def open_writer(path, storage: str = "mcap", compression: str = "none"):
    """A rosbags rosbag2 (version 9) writer, not yet opened: ``mcap`` (default) or ``sqlite3``;
    ``compression``: ``none`` or ``zstd`` (mcap: zstd-compressed chunks, transparent to readers)."""
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

    storage = str(storage).lower()
    plugins = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
    if storage not in plugins:
        raise ValueError(f"storage must be mcap or sqlite3, got {storage!r}")
    if compression not in ("none", "zstd"):
        raise ValueError(f"compression must be none or zstd, got {compression!r}")
    if compression == "zstd" and storage != "mcap":
        raise ValueError("compression zstd needs storage mcap (chunk compression)")
    w = Writer(Path(path), version=9, storage_plugin=plugins[storage])
    if compression == "zstd":
        w.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    return w


def typestore():
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_JAZZY)


def copy_bag(src, dst, exclude_types=IMAGE_TYPES, storage: str = "mcap") -> Path:
    """Copy a bag without the topics of ``exclude_types`` (default: the images), raw; files beside
    ``metadata.yaml`` (e.g. ``faults.json``) come along.  Keeps a replayed scenario's ground truth
    and encoder streams for scoring at a fraction of the size."""
    import shutil

    from rosbags.interfaces import MessageDefinitionFormat

    src, dst = Path(src), Path(dst)
    info = bag_info(src)
    Reader = _rosbags()
    w = open_writer(dst, storage)
    with Reader(src) as reader, w:
        conns = {}
        for c in reader.connections:
            if c.msgtype in exclude_types:
                continue
            fmt = c.msgdef.format if c.msgdef is not None else MessageDefinitionFormat.NONE
            kw = {"msgdef": c.msgdef.data, "rihs01": c.digest} if fmt != MessageDefinitionFormat.NONE and c.digest \
                else {"typestore": typestore()}
            conns[c.id] = w.add_connection(c.topic, c.msgtype, offered_qos_profiles=getattr(
                c.ext, "offered_qos_profiles", []), **kw)
        for c, t, raw in reader.messages(connections=[c for c in reader.connections if c.id in conns]):
            w.write(conns[c.id], t, raw)
    if src.is_dir():
        for f in src.iterdir():
            if f.is_file() and f.name != "metadata.yaml" and f not in info.files:
                shutil.copy2(f, dst / f.name)
    return dst
