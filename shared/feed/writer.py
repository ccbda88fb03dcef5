"""Writing: :class:`FeedWriter`, our messages recorded as a feed.

It writes ``name.partial`` and renames it on a clean close, so a crashed recorder never leaves
a file under the final name; it refuses to close a recording that lacks a required topic (the
project writes only complete recordings). Every channel carries the ``offered_qos_profiles``
metadata rosbag2 records, so ``ros2 bag play`` replays ``/tf_static`` latched
(:func:`handover.shared.feed.rosbag2.offered_qos_profiles`).
"""

from __future__ import annotations

import os
from pathlib import Path

from handover.shared.feed.cdr import encode_camera_info, encode_image, encode_markers, encode_tf_static, encode_truth
from handover.shared.feed.contract import (
    BODY_TOPIC,
    CAMERA_INFO_TOPIC,
    DEPTH_TOPIC,
    FEED_TOPICS,
    FORMAT_NAME,
    FORMAT_VERSION,
    METADATA_NAME,
    PROFILE,
    REQUIRED_TOPICS,
    TF_STATIC_TOPIC,
    TRUTH_TOPIC,
    FeedError,
)
from handover.shared.feed.msgdefs import msgdef
from handover.shared.feed.rosbag2 import offered_qos_profiles
from handover.shared.messages import BodyFrame, CameraInfo, DepthFrame, Message, Truth


class FeedWriter:
    """Write our messages as a recorded feed (context manager; zstd chunks).

    ``write(msg)`` takes a DepthFrame, CameraInfo, BodyFrame or Truth and logs it at
    ``log_time_ns`` (default: its ``stamp_ns``). The first CameraInfo, and any that moves the
    camera, also writes ``/tf_static``. The file appears under ``path`` only on a clean close.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        chunk_size: int = 4 * 1024 * 1024,
        compression: str = "zstd",
        metadata: dict[str, str] | None = None,
    ):
        from mcap.writer import CompressionType, Writer

        kinds = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if compression not in kinds:
            raise ValueError(f"compression {compression!r}: expected one of {', '.join(kinds)}")
        self.path = Path(path)
        self._tmp = self.path.with_name(self.path.name + ".partial")
        self._stream = open(self._tmp, "wb")
        self._writer = Writer(self._stream, chunk_size=chunk_size, compression=kinds[compression])
        self._writer.start(profile=PROFILE, library="handover")
        self._channels: dict[str, int] = {}
        self._metadata = {"format": FORMAT_NAME, "version": FORMAT_VERSION, **(metadata or {})}
        self._tf: tuple | None = None
        self._depth_mode = ""
        self.counts: dict[str, int] = {t: 0 for t in FEED_TOPICS}
        """Messages written per topic."""
        self._closed = False

    def _channel(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            type_name = FEED_TOPICS[topic]
            sid = self._writer.register_schema(type_name, "ros2msg", msgdef(type_name).encode())
            cid = self._writer.register_channel(topic, "cdr", sid, metadata={"offered_qos_profiles": offered_qos_profiles(topic)})
            self._channels[topic] = cid
        return cid

    def _put(self, topic: str, data: bytes, log_time_ns: int, sequence: int = 0) -> None:
        self._writer.add_message(self._channel(topic), log_time=log_time_ns, data=data, publish_time=log_time_ns, sequence=sequence)
        self.counts[topic] += 1

    def write(self, msg: Message, log_time_ns: int | None = None) -> None:
        """Append one of our messages, converted to its ROS 2 message."""
        if self._closed:
            raise ValueError(f"{self.path}: the feed is closed")
        t = msg.stamp_ns if log_time_ns is None else int(log_time_ns)
        if isinstance(msg, DepthFrame):
            if msg.seq > 2**32 - 1:
                raise ValueError(f"seq {msg.seq} does not fit the MCAP sequence (uint32)")
            self._put(DEPTH_TOPIC, encode_image(msg), t, msg.seq)
        elif isinstance(msg, CameraInfo):
            tf = (msg.parent_frame, msg.frame_id, msg.base_from_camera.position, msg.base_from_camera.orientation)
            if tf != self._tf:
                self._put(TF_STATIC_TOPIC, encode_tf_static(msg), t)
                self._tf = tf
            self._depth_mode = self._depth_mode or msg.depth_mode
            self._put(CAMERA_INFO_TOPIC, encode_camera_info(msg), t)
        elif isinstance(msg, BodyFrame):
            self._put(BODY_TOPIC, encode_markers(msg), t)
        elif isinstance(msg, Truth):
            self._put(TRUTH_TOPIC, encode_truth(msg), t)
        else:
            raise TypeError(f"a feed holds DepthFrame, CameraInfo, BodyFrame or Truth, not {type(msg).__name__}")

    def close(self) -> None:
        """Finish the file and move it to ``path``; refuses (FeedError) a recording that lacks
        a required topic, leaving nothing behind."""
        if self._closed:
            return
        self._closed = True
        missing = [t for t in REQUIRED_TOPICS if not self.counts[t]]
        if missing:
            self._discard()
            raise FeedError(self.path, missing[0], f"nothing was written on {', '.join(missing)}; a feed needs every required topic")
        if self._depth_mode:
            self._metadata["depth_mode"] = self._depth_mode
        self._writer.add_metadata(METADATA_NAME, self._metadata)
        self._writer.finish()
        self._stream.close()
        os.replace(self._tmp, self.path)

    def _discard(self) -> None:
        try:
            self._stream.close()
        finally:
            self._tmp.unlink(missing_ok=True)

    def abort(self) -> None:
        """Drop the recording (nothing appears under ``path``)."""
        if not self._closed:
            self._closed = True
            self._discard()

    def __enter__(self) -> FeedWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
