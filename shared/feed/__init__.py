"""The recorded feed: MCAP files in the ROS 2 profile (CDR), exactly as the feed contract
in docs/architecture.md says.

Why MCAP + ROS 2 messages rather than our own wire codec: a recording must open in Foxglove,
rerun and ``ros2 bag play``, and a bag recorded from a real Azure Kinect through the Azure
Kinect ROS driver must replay here with little or no change. So the file speaks the driver's
language, and this package translates at the edge into the project's messages
(:class:`~handover.shared.messages.DepthFrame`, :class:`~handover.shared.messages.CameraInfo`,
:class:`~handover.shared.messages.BodyFrame`, :class:`~handover.shared.messages.Truth`).

The topics, their types and what they carry are the feed contract's table in
docs/architecture.md ("The recorded feed"); their names and types live in :mod:`contract`.

Body markers follow the Azure Kinect ROS driver: ``id = body_id * 100 + joint`` (32-joint
Azure Kinect Body Tracking order), ``type`` SPHERE, 5 cm, lifetime 0.25 s, ``header.frame_id``
the depth camera frame, position in metres, orientation the joint orientation. The driver does
not publish the joint confidence; we carry it in the marker's ``text`` as ``confidence=<0-3>``
(``text`` is only drawn for TEXT_VIEW_FACING markers, so viewers ignore it, and neither the
marker's identity (ns, id) nor its colour changes with it). A marker without it in one of our
files reads as MEDIUM (2), the highest level the Body Tracking SDK reports today.

Recordings of the real driver (:mod:`kinect`, docs/kinect.md) are told apart by what they lack
(our metadata record, confidence in the markers) and converted at this edge: their
``rational_polynomial`` lens goes to the crop, their hand orientations from the SDK's joint axes
to the wrist frame, and their joint confidence is inferred from the depth image. A feed may be a
rosbag2 folder (:mod:`rosbag2`); every channel we write carries the ``offered_qos_profiles``
that ``ros2 bag play`` replays with (``/tf_static`` latched). Our own feeds take none of the
conversion paths and read exactly as before.

Choices worth knowing:

- Encoding is hand-written CDR (struct + one buffer copy): mcap-ros2-support's generic encoder
  writes ``uint8[]`` byte by byte, about half a second per depth image. Decoding the depth image
  is hand-written too (``np.frombuffer`` on the CDR data, no copy); the small messages are
  decoded by mcap-ros2-support from the schema stored *in the file*, so bags written with other
  message definitions (older or newer ``Marker`` layouts) still read.
- The writer writes ``name.partial`` and renames it on a clean close, so a crashed recorder
  never leaves a file under the final name; it refuses to close a recording that lacks a
  required topic (the project writes only complete recordings).
- :func:`open_feed` verifies the whole file at open: the profile, every required topic with its
  schema, every chunk's CRC, every message decoded and converted, camera info and image sizes
  consistent, the tf tree reaching the camera. A broken recording is refused up front with a
  :class:`FeedError` naming the file, the topic and the problem, not half-way through a replay.
- ``/tf_static`` may hold a chain (``panda_link0 -> camera_base -> depth_camera_link``, as a
  driver bag plus a calibration gives); it is composed into ``CameraInfo.base_from_camera``.
- ``DepthFrame.seq`` travels in the MCAP message ``sequence``; a bag whose sequences are all 0
  (rosbag2) gets the frame's index in the file instead. ``cell`` is not recorded: the reader
  stamps the cell it is asked for.

The package, one concern per module (no module imports one below it in this list):

=================  ===========================================================================
``contract``       topics, ROS types, frames, encodings, marker constants, the confidence
                   convention, metadata name and version, :class:`FeedError`
``msgdefs``        the ROS 2 ``.msg`` definition text, :func:`msgdef`
``rosbag2``        rosbag2 folders (``metadata.yaml``), the QoS profiles a channel offers
``kinect``         the Azure Kinect ROS driver's conventions: source detection, inferred
                   joint confidence
``cdr``            the CDR writer and the encoders (``encode_*``, :func:`truth_json`)
``decode``         the decoders (:func:`decode_image`, :func:`body_frame_from_markers`,
                   :func:`truth_from_json`, camera info fields, the tf composition)
``writer``         :class:`FeedWriter`
``reader``         :class:`FeedReader`, its records and summary, :func:`open_feed`,
                   :func:`summarize_feed`, :func:`measure_decode`,
                   :func:`feed_start_ns`
``__main__``       the CLI, ``python -m handover.shared.feed FILE [--json]``
=================  ===========================================================================

The public names (``__all__``) are re-exported here: import them from ``handover.shared.feed``.
"""

from handover.shared.feed.cdr import encode_camera_info, encode_image, encode_markers, encode_tf_static, encode_truth, truth_json
from handover.shared.feed.contract import (
    BUNDLED_FEED,
    BASE_FRAME,
    BODY_TOPIC,
    CAMERA_FRAME,
    CAMERA_INFO_TOPIC,
    CAMERA_INFO_TYPE,
    CONFIDENCE_DEFAULT,
    CONFIDENCE_RE,
    DEPTH_ENCODING,
    DEPTH_MODES,
    DEPTH_TOPIC,
    FEED_TOPICS,
    FORMAT_NAME,
    FORMAT_VERSION,
    IMAGE_TYPE,
    JOINT_ID_STRIDE,
    MARKER_ADD,
    MARKER_ARRAY_TYPE,
    MARKER_LIFETIME_NS,
    MARKER_SCALE_M,
    MARKER_SPHERE,
    METADATA_NAME,
    OPTIONAL_TOPICS,
    PROFILE,
    REQUIRED_TOPICS,
    STRING_TYPE,
    TF_MESSAGE_TYPE,
    TF_STATIC_TOPIC,
    TRUTH_TOPIC,
    FeedError,
)
from handover.shared.feed.decode import body_frame_from_markers, decode_image, truth_from_json
from handover.shared.feed.msgdefs import msgdef
from handover.shared.feed.reader import (
    FeedFrame,
    FeedItem,
    FeedReader,
    FeedSummary,
    TopicStats,
    feed_start_ns,
    measure_decode,
    open_feed,
    summarize_feed,
)
from handover.shared.feed.writer import FeedWriter

__all__ = [
    "BUNDLED_FEED",
    "BASE_FRAME",
    "BODY_TOPIC",
    "CAMERA_FRAME",
    "CAMERA_INFO_TOPIC",
    "CAMERA_INFO_TYPE",
    "CONFIDENCE_DEFAULT",
    "CONFIDENCE_RE",
    "DEPTH_ENCODING",
    "DEPTH_MODES",
    "DEPTH_TOPIC",
    "FEED_TOPICS",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "IMAGE_TYPE",
    "JOINT_ID_STRIDE",
    "MARKER_ADD",
    "MARKER_ARRAY_TYPE",
    "MARKER_LIFETIME_NS",
    "MARKER_SCALE_M",
    "MARKER_SPHERE",
    "METADATA_NAME",
    "OPTIONAL_TOPICS",
    "PROFILE",
    "REQUIRED_TOPICS",
    "STRING_TYPE",
    "TF_MESSAGE_TYPE",
    "TF_STATIC_TOPIC",
    "TRUTH_TOPIC",
    "FeedError",
    "FeedFrame",
    "FeedItem",
    "FeedReader",
    "FeedSummary",
    "FeedWriter",
    "TopicStats",
    "body_frame_from_markers",
    "decode_image",
    "encode_camera_info",
    "encode_image",
    "encode_markers",
    "encode_tf_static",
    "encode_truth",
    "feed_start_ns",
    "measure_decode",
    "msgdef",
    "open_feed",
    "summarize_feed",
    "truth_from_json",
    "truth_json",
]
