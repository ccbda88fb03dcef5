"""The camera_replay core: what to publish, and when, from a recorded feed.

Pure: it reads a :class:`~handover.shared.feed.FeedReader` and yields :class:`Emission` records with a
time offset from the start of the replay; it never sleeps, never reads a clock and never
touches Zenoh. The shell (``service.py``) owns time: it waits until each emission's ``at_s``
on its own monotonic clock and publishes. That split is what lets the tests check the schedule
exactly, and a lockstep bench drive the feed faster than real time.

The schedule is the recording's own log times, relative to the first message, divided by
``speed``. Stamps are the recorded ones. With ``loop``, pass ``k`` starts one nominal frame
period after the previous pass's last message, and its stamps are shifted by ``k`` times the
loop period (the span plus that frame period), so time on the bus keeps increasing and no two
frames share a stamp; pass 0 carries the recorded stamps unchanged.

The reader may hold a bare MCAP file or a rosbag2 folder (``metadata.yaml`` plus MCAP files, as
``ros2 bag record`` writes them), the project's own recording or the Azure Kinect ROS driver's:
the conversions happen in the reader (docs/kinect.md), so what is scheduled here is always the
project's messages. A driver recording's body frame is emitted after the depth frame it was
checked against, at the later of the two log times.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

from handover.shared import topics
from handover.shared.feed import DEPTH_TOPIC, FeedReader
from handover.shared.messages import BodyFrame, CameraInfo, DepthFrame, Message, Truth

BUS_TOPICS: dict[type[Message], topics.Topic] = {
    DepthFrame: topics.DEPTH,
    CameraInfo: topics.CAMERA_INFO,
    BodyFrame: topics.BODY,
    Truth: topics.TRUTH,
}
"""Where each feed message goes on the bus."""
NOMINAL_FPS = 30.0
"""The Azure Kinect's rate: the loop period of a feed too short to have a rate of its own."""


@dataclass(frozen=True)
class Emission:
    """One message to publish."""

    at_s: float
    """Seconds after the start of the replay (already divided by ``speed``)."""
    topic: topics.Topic
    message: Message
    frame_index: int
    """Index of the latest depth frame at this point of the pass (-1 before the first)."""
    loop: int
    """Which pass over the recording (0 first)."""
    log_time_ns: int
    """The recorded log time."""


class Replay:
    """The replay schedule of a feed at ``speed`` times its recorded rate, once or looping."""

    def __init__(self, reader: FeedReader, speed: float = 1.0, loop: bool = False):
        if not speed > 0:
            raise ValueError(f"speed {speed} must be positive")
        self.reader = reader
        self.speed = float(speed)
        self.loop = bool(loop)
        s = reader.summary
        self.start_ns = s.start_ns
        self.frame_count = s.frames
        self.span_ns = s.end_ns - s.start_ns
        fps = s.fps if s.fps > 0 else NOMINAL_FPS  # one frame: a still camera at 30 fps
        self.frame_period_ns = int(round(1e9 / fps))
        self.loop_period_ns = self.span_ns + self.frame_period_ns
        """Recorded time from the start of one pass to the start of the next."""

    @property
    def duration_s(self) -> float:
        """Wall time of one pass at this speed (first message to last)."""
        return self.span_ns / 1e9 / self.speed

    def position_s(self, emission: Emission) -> float:
        """Recorded seconds into the pass at ``emission``."""
        return (emission.log_time_ns - self.start_ns) / 1e9

    def __iter__(self) -> Iterator[Emission]:
        passes = 0
        while True:
            shift_ns = passes * self.loop_period_ns
            frame = -1
            for log_time_ns, topic, msg in self.reader.items():
                if topic == DEPTH_TOPIC:
                    frame += 1
                if shift_ns:
                    msg = msg.model_copy(update={"stamp_ns": msg.stamp_ns + shift_ns})
                at_s = (log_time_ns - self.start_ns + shift_ns) / 1e9 / self.speed
                yield Emission(at_s, BUS_TOPICS[type(msg)], msg, frame, passes, log_time_ns)
            passes += 1
            if not self.loop:
                return
