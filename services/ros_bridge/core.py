"""The bridge's core: each project message in, the ROS 2 messages it becomes out, as CDR bytes.

Pure: no Zenoh, no clock, no threads. The shell (``service.py``) feeds it what the bus delivers and
puts what it returns on rmw_zenoh's keys and on the Foxglove server. Why a core of its own: the
mapping is the contract ROS 2 users read (docs/ros2.md), so it is tested without a bus, and every
byte comes from the project's one CDR writer (:mod:`handover.shared.feed.cdr`), the one the
recorded feeds use, so a live topic and a recording of it decode the same way.

What maps to what (the table is :data:`handover.shared.ros2.ROS_TOPICS`):

- ``DepthFrame`` -> ``/depth/image_raw`` (``sensor_msgs/Image`` 16UC1);
- ``CameraInfo`` -> ``/depth/camera_info`` and ``/tf_static`` (the camera's pose in ``panda_link0``);
- ``BodyFrame`` -> ``/body_tracking_data`` (``visualization_msgs/MarkerArray``, the driver's numbering);
- ``RobotState`` -> ``/joint_states`` (the seven arm joints and both fingers) and ``/tf``
  (``panda_link0`` -> ``panda_hand_tcp``, when a forward kinematics is given), at most
  ``robot_rate_hz`` by the messages' own stamps (the arm reports at 100 Hz or more);
- ``RobotCommand`` with a trajectory -> ``/handover/plan`` (``trajectory_msgs/JointTrajectory``);
- ``GraspEstimate`` -> ``/handover/grasp`` and ``TaskerState`` -> ``/handover/tasker_state``:
  ``std_msgs/String`` holding the message's JSON (its pydantic JSON, every field, the schema in the
  panel's OpenAPI document and docs/ros2.md), because no standard ROS 2 message says what they say;
- ``Truth`` (simulated and labelled feeds) -> ``/handover/truth``, the feed contract's JSON.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from handover.shared import ros2
from handover.shared.feed.cdr import (
    encode_camera_info,
    encode_image,
    encode_joint_state,
    encode_joint_trajectory,
    encode_markers,
    encode_string,
    encode_tf_static,
    encode_transforms,
    encode_truth,
)
from handover.shared.geometry import quat_xyzw
from handover.shared.messages import (
    BodyFrame,
    CameraInfo,
    DepthFrame,
    GraspEstimate,
    Message,
    RobotCommand,
    RobotState,
    TaskerState,
    Truth,
)
from handover.shared.panda import ARM_JOINTS, BASE_LINK, FINGER_JOINTS, TCP_FRAME

INPUTS: tuple[type[Message], ...] = (DepthFrame, CameraInfo, BodyFrame, Truth, RobotState, RobotCommand, GraspEstimate,
                                     TaskerState)
"""The project messages the bridge reads."""
JOINT_NAMES: tuple[str, ...] = (*ARM_JOINTS, *FINGER_JOINTS)


@dataclass(frozen=True)
class Out:
    """One ROS 2 message to publish: its topic, its CDR bytes and the stamp of what it came from."""

    topic: ros2.RosTopic
    cdr: bytes
    stamp_ns: int


def message_json(msg: Message) -> str:
    """A message's JSON as ``/handover/grasp`` and ``/handover/tasker_state`` carry it: the
    pydantic JSON of every field (``cell`` included), compact."""
    return json.dumps(msg.model_dump(mode="json"), separators=(",", ":"), allow_nan=False)


class RosView:
    """Maps the cell's messages to ROS 2 messages; remembers only what its rate limit needs."""

    def __init__(self, robot_rate_hz: float = 30.0, tcp_pose: Callable[[np.ndarray], np.ndarray] | None = None):
        """``tcp_pose(q)``: the TCP's 4x4 pose in ``panda_link0`` (None: no robot ``/tf``)."""
        if not robot_rate_hz > 0:
            raise ValueError(f"robot_rate_hz must be positive, got {robot_rate_hz}")
        self.robot_period_ns = int(1e9 / robot_rate_hz)
        self.tcp_pose = tcp_pose
        self._last_robot_ns: int | None = None
        self.skipped = 0
        """RobotStates left out by the rate limit."""

    def convert(self, msg: Message) -> list[Out]:
        """The ROS 2 messages ``msg`` becomes (empty: none, e.g. a RobotState inside the rate limit)."""
        if isinstance(msg, DepthFrame):
            return [Out(ros2.DEPTH, encode_image(msg), msg.stamp_ns)]
        if isinstance(msg, CameraInfo):
            return [Out(ros2.CAMERA_INFO, encode_camera_info(msg), msg.stamp_ns),
                    Out(ros2.TF_STATIC, encode_tf_static(msg), msg.stamp_ns)]
        if isinstance(msg, BodyFrame):
            return [Out(ros2.BODY, encode_markers(msg), msg.stamp_ns)]
        if isinstance(msg, RobotState):
            return self._robot(msg)
        if isinstance(msg, RobotCommand):
            t = msg.trajectory
            if t is None:
                return []
            return [Out(ros2.PLAN, encode_joint_trajectory(msg.stamp_ns, BASE_LINK, ARM_JOINTS, t.times, t.positions, t.velocities),
                        msg.stamp_ns)]
        if isinstance(msg, GraspEstimate):
            return [Out(ros2.GRASP, encode_string(message_json(msg)), msg.stamp_ns)]
        if isinstance(msg, TaskerState):
            return [Out(ros2.TASKER_STATE, encode_string(message_json(msg)), msg.stamp_ns)]
        if isinstance(msg, Truth):
            return [Out(ros2.TRUTH, encode_truth(msg), msg.stamp_ns)]
        raise TypeError(f"the bridge does not map {type(msg).__name__}")

    def _robot(self, s: RobotState) -> list[Out]:
        last = self._last_robot_ns
        if last is not None and 0 <= s.stamp_ns - last < self.robot_period_ns:
            self.skipped += 1
            return []
        self._last_robot_ns = s.stamp_ns
        half = s.gripper_width / 2  # each finger joint moves half the opening
        out = [Out(ros2.JOINT_STATES, encode_joint_state(s.stamp_ns, JOINT_NAMES, (*s.q, half, half), (*s.dq, 0.0, 0.0)),
                   s.stamp_ns)]
        if self.tcp_pose is not None:
            T = np.asarray(self.tcp_pose(np.asarray(s.q, dtype=float)), dtype=float)
            q = tuple(float(c) for c in quat_xyzw(T[:3, :3]))
            out.append(Out(ros2.TF, encode_transforms(s.stamp_ns, [(BASE_LINK, TCP_FRAME, tuple(T[:3, 3]), q)]), s.stamp_ns))
        return out
