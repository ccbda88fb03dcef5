"""Reading: :class:`FeedReader`, a recorded feed verified at open and read as our messages, with
its records (:class:`FeedItem`, :class:`FeedFrame`) and summary (:class:`TopicStats`,
:class:`FeedSummary`), and the helpers :func:`open_feed`, :func:`summarize_feed`,
:func:`measure_decode` and :func:`feed_start_ns` (the start time, unverified).

Opening verifies the whole file: the profile, every required topic with its schema, every
chunk's CRC, every message decoded and converted, camera info and image sizes consistent, the
tf tree reaching the camera. A broken recording is refused up front with a :class:`FeedError`
naming the file, the topic and the problem, not half-way through a replay.

A feed is an MCAP file or a rosbag2 folder (``metadata.yaml`` plus MCAP files, as ``ros2 bag
record`` writes them), read in order as one recording. A recording of the Azure Kinect ROS
driver (no project metadata, no confidence in its markers) is read with the driver's
conventions converted at this edge, and only there (docs/kinect.md): hand orientations from the
SDK's joint axes to the wrist frame, joint confidence inferred from the depth image. The
project's own feeds take none of these paths and read exactly as they always did.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from handover.shared.feed.contract import (
    BASE_FRAME,
    BODY_TOPIC,
    CAMERA_FRAME,
    CAMERA_INFO_TOPIC,
    DEPTH_MODES,
    DEPTH_TOPIC,
    FEED_TOPICS,
    METADATA_NAME,
    PROFILE,
    REQUIRED_TOPICS,
    TF_STATIC_TOPIC,
    TRUTH_TOPIC,
    FeedError,
)
from handover.shared.feed.decode import (
    body_frame_from_markers,
    camera_info_fields,
    compose_transforms,
    decode_image,
    decoder_for,
    truth_from_json,
)
from handover.shared.body import sdk_to_wrist_axes
from handover.shared.feed.kinect import DEPTH_CHECKED_JOINTS, SOURCE_DRIVER, SOURCE_HANDOVER, SOURCES, depth_range, detect_source, infer_confidence
from handover.shared.feed.rosbag2 import bag_files, is_bag_folder
from handover.shared.handcrop import lens_coefficients
from handover.shared.messages import BodyFrame, CameraInfo, DepthFrame, Message, Pose, Truth


class FeedItem(NamedTuple):
    log_time_ns: int
    topic: str
    """The ROS topic it was recorded on, e.g. ``/depth/image_raw``."""
    message: Message


class FeedFrame(NamedTuple):
    """One camera frame of a feed: the messages that share its stamp, and the camera's info."""

    stamp_ns: int
    depth: DepthFrame
    info: CameraInfo | None
    """The latest camera info at or before this frame."""
    body: BodyFrame | None
    truth: Truth | None


@dataclass(frozen=True)
class TopicStats:
    topic: str
    type: str
    count: int
    first_ns: int
    last_ns: int

    @property
    def rate_hz(self) -> float:
        """Messages per second over the topic's span (0 with fewer than two)."""
        span = self.last_ns - self.first_ns
        return (self.count - 1) / span * 1e9 if self.count > 1 and span > 0 else 0.0


@dataclass(frozen=True)
class FeedSummary:
    """What a feed holds, measured while verifying it."""

    path: str
    size_bytes: int
    start_ns: int
    end_ns: int
    topics: dict[str, TopicStats]
    width: int
    height: int
    depth_mode: str
    frame_id: str
    parent_frame: str
    chunks: int
    compression: str
    metadata: dict[str, str] = field(default_factory=dict)
    source: str = SOURCE_HANDOVER
    """The convention the file follows (:mod:`handover.shared.feed.kinect`)."""

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9

    @property
    def frames(self) -> int:
        """Depth frames."""
        return self.topics[DEPTH_TOPIC].count

    @property
    def fps(self) -> float:
        """Depth frames per second."""
        return self.topics[DEPTH_TOPIC].rate_hz

    @property
    def has_truth(self) -> bool:
        return TRUTH_TOPIC in self.topics

    def as_dict(self) -> dict:
        return {
            "path": self.path,
            "size_bytes": self.size_bytes,
            "duration_s": round(self.duration_s, 6),
            "frames": self.frames,
            "fps": round(self.fps, 3),
            "width": self.width,
            "height": self.height,
            "depth_mode": self.depth_mode,
            "frame_id": self.frame_id,
            "parent_frame": self.parent_frame,
            "chunks": self.chunks,
            "compression": self.compression,
            "topics": {
                t: {"type": s.type, "count": s.count, "rate_hz": round(s.rate_hz, 3)} for t, s in self.topics.items()
            },
        }

    def format(self) -> str:
        """A small table for people."""
        lines = [
            f"{self.path}: {self.duration_s:.2f} s, {self.frames} depth frames at {self.fps:.2f} fps, "
            f"{self.width}x{self.height} {self.depth_mode or '?'}, {self.size_bytes / 1e6:.1f} MB "
            f"({self.chunks} {self.compression} chunks)",
        ]
        for s in self.topics.values():
            lines.append(f"  {s.topic:<22} {s.type:<36} {s.count:>6} msgs  {s.rate_hz:7.2f} Hz")
        if self.source != SOURCE_HANDOVER:
            lines.append(f"  recorded by the Azure Kinect ROS driver ({self.source}): SDK joint axes converted, "
                         "joint confidence inferred from depth (docs/kinect.md)")
        return "\n".join(lines)


class _Part:
    """One MCAP file of a feed (a bare file is one part; a rosbag2 folder holds one or more)."""

    def __init__(self, path: Path):
        from mcap.reader import make_reader

        self.path = path
        try:
            self.file = open(path, "rb")
        except OSError as exc:
            raise FeedError(path, None, f"cannot open ({exc.strerror or exc})") from None
        try:
            self._check_magic()
            try:
                self.reader = make_reader(self.file, validate_crcs=True)
                header = self.reader.get_header()
                summary = self.reader.get_summary()
            except Exception as exc:
                raise FeedError(path, None, f"not a readable MCAP file ({_short_error(exc)})") from None
            if header.profile != PROFILE:
                raise FeedError(path, None, f"MCAP profile {header.profile!r}, expected {PROFILE!r} (ROS 2, CDR)")
            if summary is None:
                raise FeedError(path, None, "no summary section (the recording was not closed properly)")
        except BaseException:
            self.file.close()
            raise
        self.summary = summary
        self.topic_of = {cid: ch.topic for cid, ch in summary.channels.items()}
        self.channels_of: dict[str, list[int]] = {}

    def _check_magic(self) -> None:
        magic = b"\x89MCAP0\r\n"
        f = self.file
        head = f.read(len(magic))
        if head != magic:
            raise FeedError(self.path, None, "not an MCAP file (no MCAP magic at the start)")
        f.seek(0, os.SEEK_END)
        if f.tell() < 2 * len(magic) or (f.seek(-len(magic), os.SEEK_END), f.read(len(magic)))[1] != magic:
            raise FeedError(self.path, None, "truncated: no MCAP magic at the end (the recording was not finished)")
        f.seek(0)

    def close(self) -> None:
        self.file.close()


class FeedReader:
    """A verified recorded feed: iterate it for ``FeedItem(log_time_ns, topic, message)`` in log
    time order, as our messages. Opening verifies the whole file (see the module docstring).

    ``path`` is an MCAP file or a rosbag2 folder (``metadata.yaml`` plus MCAP files, read in
    order as one feed; :mod:`handover.shared.feed.rosbag2`). ``source`` is the convention the
    file follows (:mod:`handover.shared.feed.kinect`): None detects it; a recording of the Azure
    Kinect ROS driver gets its hand orientations converted to the wrist frame and its joint
    confidence inferred from the depth image; the project's own feeds read unchanged."""

    def __init__(self, path: str | os.PathLike, *, cell: str = "cell0", source: str | None = None):
        self.path = Path(path)
        self.cell = cell
        if source is not None and source not in SOURCES:
            raise ValueError(f"source {source!r}: expected one of {', '.join(SOURCES)} or None")
        files = bag_files(self.path) if is_bag_folder(self.path) else [self.path]
        self._parts: list[_Part] = []
        try:
            for f in files:
                self._parts.append(_Part(f))
            self._check_channels()
            self._metadata = self._read_metadata()
            self._decoders: dict[tuple[int, int], Callable[[bytes], Any]] = {}
            self.source = source or detect_source(self._metadata, self._first_marker_text())
            """:data:`~handover.shared.feed.kinect.SOURCE_HANDOVER` or ``SOURCE_DRIVER``."""
            self._verify()
        except BaseException:
            self.close()
            raise

    # -- structure ----------------------------------------------------------------------------

    def _check_channels(self) -> None:
        by_topic: dict[str, list] = {}
        for part in self._parts:
            for ch in part.summary.channels.values():
                by_topic.setdefault(ch.topic, []).append((part, ch))
        present = ", ".join(sorted(by_topic)) or "none"
        for topic, type_name in FEED_TOPICS.items():
            chans = by_topic.get(topic)
            if not chans:
                if topic in REQUIRED_TOPICS:
                    raise FeedError(self.path, topic, f"missing: the recording has no {topic} ({type_name}) channel; topics present: {present}")
                continue
            for part, ch in chans:
                schema = part.summary.schemas.get(ch.schema_id)
                if schema is None:
                    raise FeedError(part.path, topic, "channel has no schema")
                if schema.name.replace("/msg/", "/") != type_name.replace("/msg/", "/"):
                    raise FeedError(part.path, topic, f"type {schema.name}, expected {type_name}")
                if schema.encoding != "ros2msg":
                    raise FeedError(part.path, topic, f"schema encoding {schema.encoding!r}, expected 'ros2msg'")
                if ch.message_encoding != "cdr":
                    raise FeedError(part.path, topic, f"message encoding {ch.message_encoding!r}, expected 'cdr'")
        for part in self._parts:
            part.channels_of = {t: [c.id for c in part.summary.channels.values() if c.topic == t] for t in FEED_TOPICS}
        self._channels_of = {t: [c.id for _p, c in by_topic.get(t, [])] for t in FEED_TOPICS}

    def _read_metadata(self) -> dict[str, str]:
        for part in self._parts:
            try:
                for md in part.reader.iter_metadata():
                    if md.name == METADATA_NAME:
                        return dict(md.metadata)
            except Exception as exc:
                raise FeedError(part.path, None, f"metadata unreadable ({_short_error(exc)})") from None
        return {}

    def _first_marker_text(self) -> str | None:
        """The ``text`` of the first body marker (the convention check of
        :func:`~handover.shared.feed.kinect.detect_source`), None without markers."""
        if self._metadata.get("format"):
            return None  # the metadata decides
        for part, topic, record in self._records(only=BODY_TOPIC):
            try:
                markers = self._ros(part, record.channel_id, record.data).markers
            except Exception as exc:
                raise FeedError(part.path, topic, f"message at log time {record.log_time} ns does not decode ({_short_error(exc)})") from None
            if markers:
                return markers[0].text or ""
        return None

    # -- decoding -----------------------------------------------------------------------------

    def _ros(self, part: _Part, channel_id: int, data: bytes) -> Any:
        key = (id(part), channel_id)
        dec = self._decoders.get(key)
        if dec is None:
            ch = part.summary.channels[channel_id]
            dec = self._decoders[key] = decoder_for(part.summary.schemas[ch.schema_id])
        return dec(data)

    def _decode(self, part: _Part, topic: str, record, index: int) -> Message | None:
        """:meth:`_convert`, with any failure refused as a FeedError naming the topic and time."""
        try:
            return self._convert(part, topic, record, index)
        except Exception as exc:
            raise FeedError(part.path, topic, f"message at log time {record.log_time} ns does not decode ({_short_error(exc)})") from None

    def _convert(self, part: _Part, topic: str, record, index: int) -> Message | None:
        """Our message for one MCAP message record (None for /tf_static, folded into CameraInfo)."""
        if topic == DEPTH_TOPIC:
            stamp, frame_id, depth = decode_image(record.data)
            seq = record.sequence if record.sequence or index == 0 else index
            return DepthFrame(stamp_ns=stamp, cell=self.cell, frame_id=frame_id, seq=seq, depth=depth)
        if topic == CAMERA_INFO_TOPIC:
            fields = camera_info_fields(self._ros(part, record.channel_id, record.data))
            lens_coefficients(fields["distortion_model"], fields["distortion"])  # refuses a lens the crop cannot undo
            return CameraInfo(
                **fields,
                cell=self.cell,
                depth_mode=self._metadata.get("depth_mode") or DEPTH_MODES.get((fields["width"], fields["height"]), ""),
                parent_frame=BASE_FRAME,
                base_from_camera=self._base_from(fields["frame_id"]),
            )
        if topic == BODY_TOPIC:
            frame = body_frame_from_markers(self._ros(part, record.channel_id, record.data), record.log_time, self.cell)
            if self.source == SOURCE_DRIVER and frame.bodies:
                frame = frame.model_copy(update={"bodies": [
                    b.model_copy(update={"orientations": sdk_to_wrist_axes(b.orientations)}) for b in frame.bodies
                ]})
            return frame
        if topic == TRUTH_TOPIC:
            return truth_from_json(self._ros(part, record.channel_id, record.data).data, self.cell)
        if topic == TF_STATIC_TOPIC:
            return None
        raise AssertionError(topic)

    def _base_from(self, frame_id: str) -> Pose:
        tf = self._tree.get(frame_id)
        if tf is None:
            raise ValueError(f"camera frame {frame_id!r} is not reachable from {BASE_FRAME} in /tf_static")
        return tf

    def _records(self, only: str | None = None) -> Iterator[tuple[_Part, str, Any]]:
        """Every message record in file order, part by part (``only``: of that topic), chunk by
        chunk, with each chunk's CRC checked. A chunk that does not read is refused naming its
        file and topics."""
        for part in self._parts:
            yield from self._part_records(part, only)

    def _part_records(self, part: _Part, only: str | None) -> Iterator[tuple[_Part, str, Any]]:
        from mcap.records import Chunk
        from mcap.stream_reader import breakup_chunk
        from mcap.data_stream import ReadDataStream
        from mcap.records import Message as McapMessage

        s = part.summary
        if not s.chunk_indexes:
            try:
                for _schema, channel, record in part.reader.iter_messages(log_time_order=False):
                    if only is None or channel.topic == only:
                        yield part, channel.topic, record
            except Exception as exc:
                raise FeedError(part.path, None, f"messages unreadable ({_short_error(exc)})") from None
            return
        wanted = None if only is None else set(part.channels_of.get(only, ()))
        if wanted is not None and not wanted:
            return
        for ci in s.chunk_indexes:
            if wanted is not None and ci.message_index_offsets and not wanted & ci.message_index_offsets.keys():
                continue
            topics = sorted({part.topic_of.get(cid, f"channel {cid}") for cid in ci.message_index_offsets}) or ["(not indexed)"]
            try:
                part.file.seek(ci.chunk_start_offset + 1 + 8)
                chunk = Chunk.read(ReadDataStream(part.file))
                records = breakup_chunk(chunk, validate_crc=True)
            except Exception as exc:
                raise FeedError(
                    part.path,
                    ", ".join(topics),
                    f"corrupt chunk at byte {ci.chunk_start_offset} (log times {ci.message_start_time}-{ci.message_end_time} ns): {_short_error(exc)}",
                ) from None
            for record in records:
                if isinstance(record, McapMessage):
                    topic = part.topic_of.get(record.channel_id)
                    if topic is None:
                        raise FeedError(part.path, None, f"a message on unknown channel {record.channel_id}")
                    if only is None or topic == only:
                        yield part, topic, record

    def _verify(self) -> None:
        # Pass 1, the chunks holding /tf_static (small, usually the first): the camera's pose.
        tf_edges: dict[str, tuple[str, tuple, tuple]] = {}
        for part, topic, record in self._records(only=TF_STATIC_TOPIC):
            try:
                for tr in self._ros(part, record.channel_id, record.data).transforms:
                    t, q = tr.transform.translation, tr.transform.rotation
                    tf_edges[tr.child_frame_id] = (tr.header.frame_id, (t.x, t.y, t.z), (q.x, q.y, q.z, q.w))
            except Exception as exc:
                raise FeedError(part.path, topic, f"message at log time {record.log_time} ns does not decode ({_short_error(exc)})") from None
        if not tf_edges:
            raise FeedError(self.path, TF_STATIC_TOPIC, f"has no transforms (needs {BASE_FRAME} -> {CAMERA_FRAME})")
        self._tree = self._compose_tree(tf_edges)
        # Pass 2, everything: every chunk's CRC, every message converted, counts and times.
        stats: dict[str, list[int]] = {}
        infos: list[tuple[int, int, str]] = []
        frames: list[tuple[int, int, str]] = []
        body_frames: set[str] = set()
        index = 0
        for part, topic, record in self._records():
            st = stats.setdefault(topic, [0, record.log_time, record.log_time])
            st[0] += 1
            st[1] = min(st[1], record.log_time)
            st[2] = max(st[2], record.log_time)
            if topic == TF_STATIC_TOPIC:
                continue
            msg = self._decode(part, topic, record, index)
            if topic == DEPTH_TOPIC:
                index += 1
                frames.append((msg.width, msg.height, msg.frame_id))
            elif topic == CAMERA_INFO_TOPIC:
                infos.append((msg.width, msg.height, msg.frame_id))
            elif topic == BODY_TOPIC:
                body_frames.add(msg.frame_id)
        for topic in REQUIRED_TOPICS:
            if topic not in stats:
                raise FeedError(self.path, topic, "has no messages")
        if len(set(infos)) > 1:
            raise FeedError(self.path, CAMERA_INFO_TOPIC, f"camera changes mid-recording: {sorted(set(infos))}")
        width, height, frame_id = infos[0]
        bad = [f for f in set(frames) if f != (width, height, frame_id)]
        if bad:
            raise FeedError(
                self.path, DEPTH_TOPIC,
                f"image {bad[0][0]}x{bad[0][1]} in {bad[0][2]!r} does not match camera info {width}x{height} in {frame_id!r}",
            )
        if body_frames - {frame_id}:
            raise FeedError(self.path, BODY_TOPIC, f"joints in frame {sorted(body_frames - {frame_id})[0]!r}, expected the depth camera frame {frame_id!r}")
        topic_stats = {
            t: TopicStats(t, FEED_TOPICS[t], *stats[t]) for t in FEED_TOPICS if t in stats
        }
        chunk_indexes = [ci for part in self._parts for ci in part.summary.chunk_indexes]
        compressions = sorted({ci.compression or "none" for ci in chunk_indexes}) or ["none"]
        self.summary = FeedSummary(
            path=str(self.path),
            size_bytes=sum(os.path.getsize(part.path) for part in self._parts),
            start_ns=min(s.first_ns for s in topic_stats.values()),
            end_ns=max(s.last_ns for s in topic_stats.values()),
            topics=topic_stats,
            width=width,
            height=height,
            depth_mode=self._metadata.get("depth_mode") or DEPTH_MODES.get((width, height), ""),
            frame_id=frame_id,
            parent_frame=BASE_FRAME,
            chunks=len(chunk_indexes),
            compression=",".join(compressions),
            metadata=self._metadata,
            source=self.source,
        )
        """Counts, times and rates per topic, measured by the verification pass."""

    def _compose_tree(self, edges: dict[str, tuple[str, tuple, tuple]]) -> dict[str, Pose]:
        """Pose in ``panda_link0`` of every frame the static tree connects to it."""
        out: dict[str, Pose] = {}
        for child in edges:
            chain, frame = [], child
            while frame != BASE_FRAME and frame in edges and len(chain) <= len(edges):
                parent, t, q = edges[frame]
                chain.append((t, q))
                frame = parent
            if frame != BASE_FRAME:
                continue
            acc = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
            for link in reversed(chain):
                acc = compose_transforms(acc, link)
            t, q = acc
            n = math.sqrt(sum(c * c for c in q))
            try:
                out[child] = Pose(position=t, orientation=tuple(c / n for c in q) if n else q)
            except Exception as exc:
                raise FeedError(self.path, TF_STATIC_TOPIC, f"transform {BASE_FRAME} -> {child} is invalid ({_short_error(exc)})") from None
        return out

    # -- public -------------------------------------------------------------------------------

    @property
    def files(self) -> list[Path]:
        """The MCAP files read: the file itself, or a rosbag2 folder's, in order."""
        return [part.path for part in self._parts]

    @property
    def depth_mode(self) -> str:
        """The Azure Kinect depth mode the file names, else the one its resolution implies."""
        return self.summary.depth_mode

    @property
    def has_truth(self) -> bool:
        return self.summary.has_truth

    @property
    def frame_count(self) -> int:
        return self.summary.frames

    @property
    def base_from_camera(self) -> Pose:
        return self._tree[self.summary.frame_id]

    def __iter__(self) -> Iterator[FeedItem]:
        return self.items()

    def items(self, topics: list[str] | None = None) -> Iterator[FeedItem]:
        """A fresh pass over the feed in log time order (ties in file order). ``/tf_static`` is
        folded into CameraInfo and not yielded. A driver recording's body frame comes right
        after the depth frame of its stamp, whose pixels its confidence is inferred from
        (:meth:`_with_confidence`)."""
        wanted = [t for t in (topics or FEED_TOPICS) if t != TF_STATIC_TOPIC and self._channels_of.get(t)]
        if self.source == SOURCE_DRIVER and BODY_TOPIC in wanted:
            return self._with_confidence(self._items([*wanted, *(t for t in (DEPTH_TOPIC, CAMERA_INFO_TOPIC) if t not in wanted)]), set(wanted))
        return self._items(wanted)

    def _items(self, wanted: list[str]) -> Iterator[FeedItem]:
        index = 0
        try:
            for part in self._parts:
                mine = [t for t in wanted if part.channels_of.get(t)]
                if not mine:
                    continue
                for _schema, channel, record in part.reader.iter_messages(topics=mine, log_time_order=True):
                    topic = channel.topic
                    msg = self._decode(part, topic, record, index)
                    if topic == DEPTH_TOPIC:
                        index += 1
                    yield FeedItem(record.log_time, topic, msg)
        except FeedError:
            raise
        except Exception as exc:  # the file changed under us, or a chunk went bad since open
            raise FeedError(self.path, None, f"read failed ({_short_error(exc)})") from None

    _PENDING_MAX = 8
    """Driver body frames held at most while waiting for their depth frame."""

    def _with_confidence(self, items: Iterator[FeedItem], wanted: set[str]) -> Iterator[FeedItem]:
        """A driver recording's items with each body frame's confidence inferred from the depth
        frame of the same stamp (:func:`~handover.shared.feed.kinect.infer_confidence`). A body
        frame read before its depth frame waits for it (logged then at the depth frame's time);
        one whose depth frame never comes is judged by projection alone."""
        info: CameraInfo | None = None
        depths: dict[int, np.ndarray] = {}
        pending: dict[int, FeedItem] = {}

        def release(item: FeedItem, log_time_ns: int) -> FeedItem:
            return FeedItem(max(item.log_time_ns, log_time_ns), item.topic, self._confident(item.message, depths.get(item.message.stamp_ns), info))

        for item in items:
            msg = item.message
            if isinstance(msg, CameraInfo):
                info = msg
            elif isinstance(msg, DepthFrame):
                depths[msg.stamp_ns] = msg.depth
                while len(depths) > self._PENDING_MAX:
                    del depths[min(depths)]
                if item.topic in wanted:
                    yield item
                for stamp in sorted(pending):
                    if stamp <= msg.stamp_ns:
                        yield release(pending.pop(stamp), item.log_time_ns)
                continue
            elif isinstance(msg, BodyFrame):
                if not msg.bodies:  # nobody tracked: nothing to judge, nothing to wait for
                    yield item
                elif msg.stamp_ns in depths or (depths and max(depths) > msg.stamp_ns):
                    yield release(item, item.log_time_ns)
                else:
                    pending[msg.stamp_ns] = item
                    while len(pending) > self._PENDING_MAX:
                        yield release(pending.pop(min(pending)), item.log_time_ns)
                continue
            if item.topic in wanted:
                yield item
        for stamp in sorted(pending):
            yield release(pending.pop(stamp), 0)

    def _confident(self, frame: BodyFrame, depth: np.ndarray | None, info: CameraInfo | None) -> BodyFrame:
        if info is None or not frame.bodies:
            return frame
        lens = lens_coefficients(info.distortion_model, info.distortion)
        rng = depth_range(info.depth_mode)
        bodies = [
            b.model_copy(update={"confidence": infer_confidence(b.positions, depth, info.fx, info.fy, info.cx, info.cy, lens, rng, DEPTH_CHECKED_JOINTS)})
            for b in frame.bodies
        ]
        return frame.model_copy(update={"bodies": bodies})

    def frames(self) -> Iterator[FeedFrame]:
        """A pass over the feed frame by frame: each depth frame with the body frame and truth of
        the same stamp (recorded side by side, in any order) and the latest camera info."""
        info: CameraInfo | None = None
        group: dict[type, Message] = {}
        stamp: int | None = None

        def flush():
            if DepthFrame in group:
                return FeedFrame(stamp, group[DepthFrame], info, group.get(BodyFrame), group.get(Truth))
            return None

        for item in self.items():
            msg = item.message
            if isinstance(msg, CameraInfo):
                info = msg
                continue
            if msg.stamp_ns != stamp:
                done = flush()
                if done is not None:
                    yield done
                group, stamp = {}, msg.stamp_ns
            group[type(msg)] = msg
        done = flush()
        if done is not None:
            yield done

    def close(self) -> None:
        for part in self._parts:
            part.close()

    def __enter__(self) -> FeedReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_feed(path: str | os.PathLike, *, cell: str = "cell0", source: str | None = None) -> FeedReader:
    """Open and verify a recorded feed (an MCAP file or a rosbag2 folder); raises
    :class:`FeedError` naming what is wrong."""
    return FeedReader(path, cell=cell, source=source)


def feed_start_ns(path: str | os.PathLike) -> int | None:
    """The first log time of a feed from its MCAP summary's statistics, without verifying the
    messages (None where a part has no statistics). Why a second way: verifying reads and
    converts every frame (29 s for a 48 s feed on a slow machine), and a replay that only needs
    its clock's start before it verifies would otherwise pay that twice. Structure errors (not
    MCAP, truncated, no summary) raise :class:`FeedError` as :func:`open_feed` does."""
    p = Path(path)
    starts = []
    for f in bag_files(p) if is_bag_folder(p) else [p]:
        part = _Part(f)
        try:
            stats = part.summary.statistics
            if stats is None or stats.message_count == 0:
                return None
            starts.append(int(stats.message_start_time))
        finally:
            part.close()
    return min(starts) if starts else None


def summarize_feed(path: str | os.PathLike) -> FeedSummary:
    """Duration, counts and rates per topic of a feed (verifying it on the way)."""
    with open_feed(path) as reader:
        return reader.summary


def measure_decode(reader: FeedReader, repeat: int = 3) -> dict[str, float]:
    """Decode cost per depth frame, milliseconds: ``convert`` (CDR bytes -> DepthFrame, the
    part this module owns) p50/p95 over every frame ``repeat`` times, and ``read`` (a full pass
    over the depth topic: chunk read, CRC, zstd, convert) per frame."""
    from mcap.reader import make_reader

    records = []
    for part in reader._parts:
        with open(part.path, "rb") as f:
            records += [(part, m) for _s, _c, m in make_reader(f).iter_messages(topics=[DEPTH_TOPIC], log_time_order=False)]
    times = []
    for _ in range(repeat):
        for i, (part, record) in enumerate(records):
            t = time.perf_counter()
            reader._convert(part, DEPTH_TOPIC, record, i)
            times.append(time.perf_counter() - t)
    t = time.perf_counter()
    n = sum(1 for _ in reader.items([DEPTH_TOPIC]))
    read = (time.perf_counter() - t) / max(n, 1)
    ms = np.array(times) * 1e3
    return {
        "frames": len(records),
        "convert_p50_ms": float(np.percentile(ms, 50)),
        "convert_p95_ms": float(np.percentile(ms, 95)),
        "read_per_frame_ms": read * 1e3,
    }


def _short_error(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    first = text[0] if text else ""
    if hasattr(exc, "errors") and callable(exc.errors):  # pydantic ValidationError
        try:
            err = exc.errors()[0]
            first = f"{'.'.join(str(p) for p in err['loc'])}: {err['msg']}"
        except Exception:
            pass
    return f"{type(exc).__name__}: {first}" if not isinstance(exc, ValueError) or not first else first
