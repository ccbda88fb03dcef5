"""The live bus as ROS 2 sees it: rmw_zenoh's key expressions, type hashes, liveliness tokens, attachments.

Why here, in the contract: the bridge (``services/ros_bridge``) publishes these keys, and the bus's
access-control list (:mod:`handover.shared.access`) grants exactly them to the bridge's user and no
more, so both read one table (:data:`ROS_TOPICS`). Nothing here touches Zenoh; it is strings and bytes.

What rmw_zenoh (ROS 2 Jazzy and later) expects, after its design document (docs/ros2.md says it
for people):

- data: a put on ``<domain>/<topic without its leading slash>/<DDS type>/<type hash>`` whose
  payload is the CDR-encoded message (the 4-byte encapsulation header first) and whose
  attachment is ``i64 sequence number | i64 source timestamp (ns since the epoch) | u8 16 | 16
  bytes of publisher GID``, little-endian (zenoh-ext's serialization of those three fields);
- discovery: liveliness tokens ``@ros2_lv/<domain>/<zid>/<node id>/<node id>/NN/%/<namespace>/<node>``
  for the node and ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/MP/%/<namespace>/<node>/<topic>/<DDS
  type>/<type hash>/<qos>`` for each publisher, every ``/`` inside a part written ``%``;
- the type hash: REP-2016's RIHS01, SHA-256 over the JSON type description of the type and every
  type it references, computed here from the ``.msg`` text in :mod:`handover.shared.feed.msgdefs`
  (the one place the project keeps ROS 2 definitions).
"""

from __future__ import annotations

import hashlib
import json
import re
import struct
from dataclasses import dataclass

from handover.shared.feed import contract
from handover.shared.feed.msgdefs import definition, dependencies

ADMIN_SPACE = "@ros2_lv"
NODE_NAME = "handover_bridge"
"""The bridge's ROS 2 node name; its namespace is the cell (``/<cell>``, ``-`` written ``_``)."""
GID_SIZE = 16
"""RMW_GID_STORAGE_SIZE of Jazzy."""

QOS_DEFAULT = "::,10:,:,:,,"
"""Reliable, volatile, keep last 10: rmw_zenoh's compact QoS string with defaults elided."""
QOS_LATCHED = ":1:,1:,:,:,,"
"""Reliable, transient local, keep last 1: what tf_static publishers offer."""
QOS_SENSOR = "2::,5:,:,:,,"
"""Best effort, keep last 5: the sensor-data profile (depth images, markers)."""

JOINT_STATE_TYPE = "sensor_msgs/msg/JointState"
TRAJECTORY_TYPE = "trajectory_msgs/msg/JointTrajectory"


@dataclass(frozen=True)
class RosTopic:
    """One ROS 2 topic of the live view: its name, its type and the QoS its publisher offers."""

    name: str
    type: str
    qos: str = QOS_DEFAULT
    content: str = ""

    @property
    def dds_type(self) -> str:
        return dds_type_name(self.type)

    @property
    def type_hash(self) -> str:
        return type_hash(self.type)

    def key(self, domain: int | str) -> str:
        """The data key expression in ``domain`` (a number, or ``*`` for any)."""
        return f"{domain}/{self.name.lstrip('/')}/{self.dds_type}/{self.type_hash}"


DEPTH = RosTopic(contract.DEPTH_TOPIC, contract.IMAGE_TYPE, QOS_SENSOR, "DepthFrame: 16UC1 millimetres, 0 = invalid")
CAMERA_INFO = RosTopic(contract.CAMERA_INFO_TOPIC, contract.CAMERA_INFO_TYPE, QOS_DEFAULT, "CameraInfo: pinhole intrinsics")
BODY = RosTopic(contract.BODY_TOPIC, contract.MARKER_ARRAY_TYPE, QOS_SENSOR,
                "BodyFrame: 32 SPHERE markers per body, id = body_id * 100 + joint, text confidence=<0-3>")
TF_STATIC = RosTopic(contract.TF_STATIC_TOPIC, contract.TF_MESSAGE_TYPE, QOS_LATCHED,
                     "panda_link0 -> depth_camera_link, from CameraInfo (republished with every CameraInfo)")
TF = RosTopic("/tf", contract.TF_MESSAGE_TYPE, QOS_DEFAULT, "panda_link0 -> panda_hand_tcp, from RobotState")
JOINT_STATES = RosTopic("/joint_states", JOINT_STATE_TYPE, QOS_DEFAULT,
                        "RobotState: panda_joint1..7 (position, velocity) and the two finger joints (half the width each)")
PLAN = RosTopic("/handover/plan", TRAJECTORY_TYPE, QOS_DEFAULT, "the trajectory of the last RobotCommand that carried one")
GRASP = RosTopic("/handover/grasp", contract.STRING_TYPE, QOS_DEFAULT, "GraspEstimate as JSON (docs/ros2.md)")
TASKER_STATE = RosTopic("/handover/tasker_state", contract.STRING_TYPE, QOS_DEFAULT, "TaskerState as JSON (docs/ros2.md)")
TRUTH = RosTopic(contract.TRUTH_TOPIC, contract.STRING_TYPE, QOS_DEFAULT, "Truth (simulated or labelled feeds): the feed's JSON")

ROS_TOPICS: tuple[RosTopic, ...] = (DEPTH, CAMERA_INFO, BODY, TF_STATIC, TF, JOINT_STATES, PLAN, GRASP, TASKER_STATE, TRUTH)
"""Every topic the bridge publishes; the ACL grants the bridge these keys and no other."""


# -- names ------------------------------------------------------------------------------------


def dds_type_name(ros_type: str) -> str:
    """``sensor_msgs/msg/Image`` -> ``sensor_msgs::msg::dds_::Image_`` (the name rmw_zenoh puts in keys)."""
    pkg, kind, name = ros_type.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def mangle(name: str) -> str:
    """A name as one key chunk: every ``/`` written ``%`` (the empty or root name: ``%``)."""
    return name.replace("/", "%") if name and name != "/" else "%"


def node_namespace(cell: str) -> str:
    """The bridge node's namespace for ``cell``: ``/<cell>`` in ROS's alphabet (``-`` becomes ``_``)."""
    return "/" + cell.replace("-", "_")


def node_token(domain: int, zid: str, cell: str, node_id: int = 0) -> str:
    """The bridge node's liveliness token."""
    return f"{ADMIN_SPACE}/{domain}/{zid}/{node_id}/{node_id}/NN/%/{mangle(node_namespace(cell))}/{NODE_NAME}"


def publisher_token(domain: int, zid: str, cell: str, topic: RosTopic, entity_id: int, node_id: int = 0) -> str:
    """The liveliness token of the bridge's publisher on ``topic``."""
    return (f"{ADMIN_SPACE}/{domain}/{zid}/{node_id}/{entity_id}/MP/%/{mangle(node_namespace(cell))}/{NODE_NAME}/"
            f"{mangle(topic.name)}/{topic.dds_type}/{topic.type_hash}/{topic.qos}")


def token_keys(cell: str) -> str:
    """Every liveliness token the bridge of ``cell`` may declare, as one key expression (the ACL's)."""
    return f"{ADMIN_SPACE}/*/*/*/*/*/%/{mangle(node_namespace(cell))}/{NODE_NAME}/**"


def attachment(sequence: int, timestamp_ns: int, gid: bytes) -> bytes:
    """rmw_zenoh's publication attachment: i64 sequence, i64 source timestamp, then the GID as a
    zenoh-ext sequence (its length as one LEB128 byte, 16, then the bytes)."""
    if len(gid) != GID_SIZE:
        raise ValueError(f"a publisher GID is {GID_SIZE} bytes, not {len(gid)}")
    return struct.pack("<qqB", sequence, timestamp_ns, GID_SIZE) + gid


# -- RIHS01 type hashes -------------------------------------------------------------------------

_FIELD_TYPES = {
    "nested": 1, "int8": 2, "uint8": 3, "int16": 4, "uint16": 5, "int32": 6, "uint32": 7, "int64": 8, "uint64": 9,
    "float32": 10, "float64": 11, "char": 3, "bool": 15, "byte": 16, "string": 17, "wstring": 18,
}
"""type_description_interfaces/FieldType ids (``char`` is a uint8 in ROS 2 .msg files)."""
_ARRAY, _BOUNDED, _UNBOUNDED = 48, 96, 144
"""Added to the element's id for a fixed array, a bounded and an unbounded sequence."""
_FIELD = re.compile(r"^(?P<base>[A-Za-z0-9_/]+)(?P<bound><=\d+)?(?:\[(?P<seq><=)?(?P<n>\d*)\])?$")


def _full_name(base: str, pkg: str) -> str:
    if "/" not in base:
        return f"{pkg}/msg/{base}"
    a, b = base.split("/")[0], base.split("/")[-1]
    return f"{a}/msg/{b}"


def _description(type_name: str) -> dict:
    """One type's description (``pkg/msg/Type``): its fields in order, constants left out."""
    pkg = type_name.split("/")[0]
    fields = []
    for line in definition(type_name).splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        ftype, fname = parts[:2]
        if "=" in fname or (len(parts) > 2 and parts[2].startswith("=")):
            continue  # a constant (``int32 SPHERE=2``); a third word alone is a default value
        m = _FIELD.match(ftype)
        if m is None:
            raise ValueError(f"{type_name}: cannot read the field type {ftype!r}")
        base = m["base"]
        if m["bound"]:
            raise ValueError(f"{type_name}: bounded strings are not used here")
        nested = base not in _FIELD_TYPES
        tid = _FIELD_TYPES["nested" if nested else base]
        capacity = 0
        if m.group(0).endswith("]"):
            if m["seq"]:
                tid, capacity = tid + _BOUNDED, int(m["n"])
            elif m["n"]:
                tid, capacity = tid + _ARRAY, int(m["n"])
            else:
                tid += _UNBOUNDED
        fields.append({"name": fname, "type": {"type_id": tid, "capacity": capacity, "string_capacity": 0,
                                                "nested_type_name": _full_name(base, pkg) if nested else ""}})
    return {"type_name": type_name, "fields": fields}


def type_hash(type_name: str) -> str:
    """The RIHS01 hash of a ROS 2 message type (``pkg/msg/Type``), as ROS 2 Jazzy computes it."""
    full = _full_name(type_name.split("/")[0] + "/" + type_name.split("/")[-1], "")
    refs = sorted(_full_name(d, "") for d in dependencies(full))
    doc = {"type_description": _description(full), "referenced_type_descriptions": [_description(r) for r in refs]}
    text = json.dumps(doc, ensure_ascii=True, allow_nan=False, separators=(", ", ": "))
    return "RIHS01_" + hashlib.sha256(text.encode()).hexdigest()
