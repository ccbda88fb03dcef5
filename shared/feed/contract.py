"""The feed contract: what a writer and a reader of a recorded feed must agree on.

Topic names and their ROS 2 types, the frames, the depth encoding, how body markers are
numbered and drawn, the confidence convention, the metadata record's name and version, and
:class:`FeedError`, the one error a broken recording raises. The table and the reasons are in
the package docstring (:mod:`handover.shared.feed`) and the feed contract in docs/architecture.md.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from handover.shared.body import CONFIDENCE_MEDIUM

DEPTH_TOPIC = "/depth/image_raw"
CAMERA_INFO_TOPIC = "/depth/camera_info"
BODY_TOPIC = "/body_tracking_data"
TF_STATIC_TOPIC = "/tf_static"
TRUTH_TOPIC = "/handover/truth"

IMAGE_TYPE = "sensor_msgs/msg/Image"
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
MARKER_ARRAY_TYPE = "visualization_msgs/msg/MarkerArray"
TF_MESSAGE_TYPE = "tf2_msgs/msg/TFMessage"
STRING_TYPE = "std_msgs/msg/String"

REQUIRED_TOPICS: dict[str, str] = {
    DEPTH_TOPIC: IMAGE_TYPE,
    CAMERA_INFO_TOPIC: CAMERA_INFO_TYPE,
    BODY_TOPIC: MARKER_ARRAY_TYPE,
    TF_STATIC_TOPIC: TF_MESSAGE_TYPE,
}
"""Every recording has these topics, with these types."""
OPTIONAL_TOPICS: dict[str, str] = {TRUTH_TOPIC: STRING_TYPE}
"""Labelled recordings only."""
FEED_TOPICS: dict[str, str] = {**REQUIRED_TOPICS, **OPTIONAL_TOPICS}

DEPTH_ENCODING = "16UC1"
CAMERA_FRAME = "depth_camera_link"
BASE_FRAME = "panda_link0"
PROFILE = "ros2"
MARKER_SPHERE = 2
MARKER_ADD = 0
MARKER_SCALE_M = 0.05
MARKER_LIFETIME_NS = 250_000_000
"""The driver's 0.25 s: a marker outlives a late frame at 5 fps but not a lost body."""
JOINT_ID_STRIDE = 100
"""``marker.id = body_id * 100 + joint``, as the Azure Kinect ROS driver numbers them."""
CONFIDENCE_DEFAULT = CONFIDENCE_MEDIUM
"""MEDIUM: what a marker without ``confidence=`` in its text reads as in one of the project's
files. A real driver recording's confidence is inferred instead (:mod:`handover.shared.feed.kinect`)."""
CONFIDENCE_RE = re.compile(r"confidence=(\d+)")
"""The joint confidence in a body marker's ``text``: ``confidence=<0-3>``."""
METADATA_NAME = "handover"
FORMAT_VERSION = "1"
FORMAT_NAME = "handover-feed"
"""The ``format`` entry of the metadata record."""

DEPTH_MODES: dict[tuple[int, int], str] = {
    (320, 288): "NFOV_2X2BINNED",
    (640, 576): "NFOV_UNBINNED",
    (512, 512): "WFOV_2X2BINNED",
    (1024, 1024): "WFOV_UNBINNED",
}
"""Azure Kinect depth modes by (width, height): the fallback when a file names none."""
DEPTH_MODE_RANGES: dict[str, tuple[float, float]] = {
    "NFOV_2X2BINNED": (0.5, 5.46),
    "NFOV_UNBINNED": (0.5, 3.86),
    "WFOV_2X2BINNED": (0.25, 2.88),
    "WFOV_UNBINNED": (0.25, 2.21),
}
"""Each depth mode's operating range (m), Azure Kinect DK hardware specification."""


BUNDLED_FEED = Path(__file__).resolve().parents[2] / "data" / "hold-pinch-side.mcap"
"""The recording shipped with the project (1 s, right hand, pinch-side): ``data/`` of the clone,
or ``handover/data/`` where pip installed the package (setup.py ships the folder as package
data; both sit two levels above this module)."""


class FeedError(ValueError):
    """A recording that breaks the contract (or cannot be read). Names the file, the topic (None
    when the problem is the file as a whole) and the problem."""

    def __init__(self, path: str | os.PathLike, topic: str | None, problem: str):
        self.path = str(path)
        self.topic = topic
        self.problem = problem
        super().__init__(f"{self.path}: {topic}: {problem}" if topic else f"{self.path}: {problem}")
