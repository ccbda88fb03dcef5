"""The closed-loop world: the person presents, lets go, flinches; the camera sees the robot."""

from __future__ import annotations

import numpy as np
import pytest

from handover.services.planner.ik import IKSolver
from handover.shared.body import CONFIDENCE_LOW, HAND_JOINTS
from handover.shared.messages import RobotState
from handover.shared.panda import GRIPPER_WIDTH_MAX, Q_HOME, load_panda, tcp_pose
from handover.shared.taxonomy import HOLDING_CLASSES
from handover.world import closed_loop as cl
from handover.world.closed_loop import ClosedLoopWorld, draw_script
from handover.world.hand import HandModel, subject
from handover.world.robot import robot_primitives, segment_blocked

DOWN = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])


def state(q=Q_HOME, width=GRIPPER_WIDTH_MAX, attached=False, object_position=None) -> RobotState:
    return RobotState(stamp_ns=0, cell="cell0", q=tuple(float(v) for v in q), dq=(0.0,) * 7, gripper_width=width,
                      gripper_moving=False, gripper_holding=attached, mode="idle", object_attached=attached,
                      object_position=object_position)


def ik_at(T: np.ndarray) -> np.ndarray:
    r = IKSolver(12, 0).solve(T, [Q_HOME])
    assert r.ok, r.reason
    return r.q


def test_robot_primitives_follow_the_arm():
    p = robot_primitives(Q_HOME, 0.08)
    assert len(p.cap_r) == 6 and len(p.box_h) == 3
    tcp = tcp_pose(Q_HOME)[:3, 3]
    fingers = p.box_c[1:]
    # the finger boxes straddle the TCP, 8 cm apart plus their own width, and end at it
    assert np.linalg.norm(fingers[0] - fingers[1]) == pytest.approx(0.08 + 2 * cl_finger_half(), abs=1e-6)
    assert np.all(np.linalg.norm(fingers - tcp, axis=1) < 0.06)
    assert p.cap_a[0][2] == pytest.approx(0.05) and p.cap_b[-1][2] > 0.5  # base column up to the flange


def cl_finger_half() -> float:
    from handover.world.robot import FINGER_HALF

    return float(FINGER_HALF[1])


def test_the_contact_prefilter_keeps_every_touch_of_the_exact_test():
    """check_contact gives gripper_min_distance only the skin that the bounding sphere of one
    of its gripper shapes reaches (cl.gripper_reach): around the hand, the verdict is the
    exact test's over the whole skin."""
    from handover.shared.panda import _gripper_poses, gripper_min_distance

    c0, slide, radii = cl._gripper_spheres()
    for width in (0.0, 0.04, GRIPPER_WIDTH_MAX):  # gripper_min_distance's own bounding spheres
        for (shape, T), c, r in zip(_gripper_poses(np.eye(4), width), c0 + width * slide, radii, strict=True):
            assert np.allclose(T[:3, :3] @ shape.center + T[:3, 3], c) and r == shape.radius
            assert np.linalg.norm(c - cl.GRIPPER_CENTRE) + r <= cl.GRIPPER_BOUND_M  # within CONTACT_RANGE_M of a palm, with room
    w = ClosedLoopWorld("attentive", 0, 0)
    w.update(w.presenting_since() + 1.0, state())
    skin, palm = w.scene.hand_skin("right"), w.scene.hand_position("right")
    rng = np.random.default_rng(0)
    touches = 0
    for _ in range(200):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = np.linalg.qr(rng.normal(size=(3, 3)))[0], palm + rng.normal(0.0, 0.07, 3)
        T[:3, 0] *= np.linalg.det(T[:3, :3])  # a rotation
        width = float(rng.uniform(0.0, GRIPPER_WIDTH_MAX))
        exact = gripper_min_distance(T, width, skin.capsule_list(), skin.sphere_list()) <= 0.0
        near, near_s = cl.gripper_reach(T, width, skin)
        capsules = [(skin.a[i], skin.b[i], float(skin.r[i])) for i in near]
        spheres = [(skin.sphere_c[i], float(skin.sphere_r[i])) for i in near_s]
        assert exact == (bool(capsules or spheres) and gripper_min_distance(T, width, capsules, spheres) <= 0.0)
        touches += exact
    assert 20 < touches < 180  # both verdicts come up


def test_attentive_persons_cycle_the_five_grasps_and_hold_still():
    labels = []
    for i in range(5):
        w = ClosedLoopWorld("attentive", 0, i)
        labels.append(w.script.label)
        w.update(w.presenting_since() + 0.5, None)
        a = w.scene.hand_position("right")
        w.update(w.presenting_since() + 2.5, None)
        b = w.scene.hand_position("right")
        assert np.linalg.norm(a - b) < 0.012  # a few millimetres of sway
        assert w.truth(0).hands[0].holding and w.truth(0).hands[0].label == w.script.label
    assert labels == list(HOLDING_CLASSES)


def test_freeform_and_distracted_persons():
    hand = HandModel(subject(0, cl.SUBJECT_BASE))
    free = [draw_script("freeform", 0, i, hand, "right") for i in range(60)]
    share = np.mean([not s.in_taxonomy for s in free])
    assert 0.1 < share < 0.4  # the paper: 23 % of freeform grasps outside the taxonomy
    assert all(s.pose.variant.startswith("untaxonomic:") for s in free if not s.in_taxonomy)
    dis = [draw_script("distracted", 0, i, hand, "right") for i in range(40)]
    changes = [s for s in dis if s.change_to is not None]
    assert 0.25 < len(changes) / len(dis) < 0.75 and all(s.change_to.label != s.pose.label for s in changes)
    assert all(s.drift_m > 0 for s in dis) and sum(len(s.moves) for s in dis) > 10
    with pytest.raises(ValueError, match="unknown condition"):
        draw_script("sleepy", 0, 0, hand, "right")


def test_the_person_lets_go_when_the_robot_holds_the_block_and_it_lands_where_the_robot_put_it():
    w = ClosedLoopWorld("attentive", 0, 0)
    t = w.presenting_since() + 1.0
    w.update(t, state())
    T_block = w.block_pose()
    assert w.holding and T_block is not None
    w.update(t + 0.1, state(attached=True))
    assert w.block_state == "gripper" and w.released_at == pytest.approx(t + 0.1 + cl.RELEASE_DELAY_S)
    assert not w.let_go(t + 0.1) and w.let_go(t + 0.1 + cl.RELEASE_DELAY_S)
    w.update(t + 0.5, state(attached=True))
    assert not w.truth(0).hands[0].holding  # the hand opened
    # the block rides with the TCP from then on
    q = Q_HOME.copy()
    q[0] += 0.4
    w.update(t + 0.6, state(q=q, attached=True))
    moved = w.block_pose()[:3, 3]
    local = np.linalg.inv(tcp_pose(Q_HOME)) @ T_block
    assert np.allclose(moved, (tcp_pose(q) @ local)[:3, 3], atol=1e-9)
    # the robot lets go: the block is where the stand-in says it fell
    w.update(t + 0.7, state(q=q, attached=False, object_position=(0.3, -0.4, 0.02)))
    assert w.block_state == "table" and np.allclose(w.landed, (0.3, -0.4, 0.02))
    w.update(t + 3.0, state(q=q))
    assert w.scene.hand_position("right")[2] < w.palm0[2] - 0.2  # the arm went back down to the side


def test_a_planted_contact_is_counted_once_and_the_person_pulls_back():
    w = ClosedLoopWorld("attentive", 0, 0)
    t = w.presenting_since() + 1.0
    w.update(t, state())
    palm = w.scene.hand_position("right")
    assert not w.check_contact(t, Q_HOME, GRIPPER_WIDTH_MAX)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = DOWN, palm + np.array([0.0, 0.0, 0.01])  # fingertips into the palm
    q = ik_at(T)
    assert w.check_contact(t, q, GRIPPER_WIDTH_MAX)
    assert w.check_contact(t + 0.05, q, GRIPPER_WIDTH_MAX) and w.contacts == 1  # one touch, one count
    assert [e.what for e in w.events] == ["gripper touched the hand", "person pulled back"]
    w.update(t + cl.FLINCH_S + 0.2, state(q=q))
    back = w.scene.hand_position("right") - palm
    assert back[0] > 0.08  # towards the person
    # while the gripper stays where the hand was, the hand stays back
    for k in range(1, 25):
        w.update(t + cl.FLINCH_S + 0.1 * k, state(q=q))
    assert w.scene.hand_position("right")[0] - palm[0] > 0.08
    # once the robot has gone, the block is offered again where it was
    t2 = t + cl.FLINCH_S + 2.5
    for k in range(20):
        w.update(t2 + 0.1 * k, state(q=Q_HOME))
    assert "person offered the block again" in [e.what for e in w.events]
    assert np.linalg.norm(w.scene.hand_position("right") - palm) < 0.02


def test_the_arm_between_camera_and_hand_occludes_it():
    w = ClosedLoopWorld("attentive", 0, 0)
    t = w.presenting_since() + 1.0
    w.update(t, state())
    body = w.track(0)
    right = HAND_JOINTS["right"][1]
    assert int(body.bodies[0].confidence[right]) >= 2
    info = w.camera_info(0)
    palm = w.scene.hand_position("right")
    p = np.linalg.inv(w.T_cam) @ np.append(palm, 1.0)
    u, v = int(info.fx * p[0] / p[2] + info.cx), int(info.fy * p[1] / p[2] + info.cy)

    def seen(frame) -> int:
        return int(np.count_nonzero(frame.depth[v - 7:v + 8, u - 7:u + 8]))

    before = seen(w.depth(0, 0, body))
    cam = w.T_cam[:3, 3]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = DOWN, cam + 0.55 * (palm - cam) - np.array([0.0, 0.0, 0.07])  # the Franka hand on the sight line
    q = ik_at(T)
    assert segment_blocked(cam, palm, robot_primitives(q, 0.0))
    w.update(t + 0.1, state(q=q, width=0.0))
    body = w.track(1)
    assert int(body.bodies[0].confidence[right]) == CONFIDENCE_LOW
    # the crop-only frame reads nothing where the arm hides the hand (it is nearer than the crop's window)
    assert before > 100 and seen(w.depth(1, 1, body)) < 0.5 * before


def test_depth_frames_cover_only_the_hands_and_the_classifier_reads_them():
    from handover.services.classifier.core import Classifier
    from handover.services.classifier.model import GraspModel

    clf = Classifier(GraspModel.load())
    right = 0
    total = 0
    for i in range(5):
        w = ClosedLoopWorld("attentive", 7, i)
        for k in range(3):
            w.update(w.presenting_since() + 0.5 + 0.4 * k, state())
            body = w.track(k)
            frame = w.depth(k, k, body)
            assert 0 < np.count_nonzero(frame.depth) < 0.5 * frame.depth.size
            est = next(e for e in clf.classify(frame, body, w.camera_info(k)) if e.side == "right")
            right += est.status == "ok" and est.label == w.script.label
            total += 1
    assert right / total >= 0.8


def test_the_world_renders_the_same_with_its_memos():
    """The world keeps a DepthMemo over its frames and remembers the arm's drawing and TCP
    while it stands still: a world without the depth memo, driven alike (the arm reaching in
    onto the hand, stopping, closing its fingers; the hand swaying and flinching), gives the
    same frames, and the arm's drawing is the one for its latest state."""
    a, b = ClosedLoopWorld("freeform", 2, 3), ClosedLoopWorld("freeform", 2, 3)
    b._depth_memo = None
    t0 = a.presenting_since() + 0.5
    for w in (a, b):
        w.update(t0, state())
    target = np.eye(4)
    target[:3, :3], target[:3, 3] = DOWN, a.scene.hand_position("right") + np.array([0.0, 0.0, 0.01])
    q_near = ik_at(target)
    for k in range(24):
        t = t0 + 0.2 * k
        s = min(k, 10) / 10.0
        q = (1 - s) * Q_HOME + s * q_near  # in, then still
        width = GRIPPER_WIDTH_MAX if k < 16 else 0.02
        for w in (a, b):
            w.update(t, state(q=q, width=width))
            w.check_contact(t + 0.05, q, width)
        assert np.array_equal(a._robot_prims.cap_a, robot_primitives(q, width).cap_a)
        assert np.array_equal(a._robot_prims.box_c, robot_primitives(q, width).box_c)
        assert np.array_equal(a._tcp(q), tcp_pose(q))
        ba, bb = a.track(k), b.track(k)
        assert np.array_equal(ba.bodies[0].confidence, bb.bodies[0].confidence)
        assert np.array_equal(a.depth(k, k, ba).depth, b.depth(k, k, bb).depth)
    assert a.contacts == b.contacts == 1 and [e.what for e in a.events] == [e.what for e in b.events]


def test_the_world_is_deterministic():
    a, b = ClosedLoopWorld("distracted", 3, 4), ClosedLoopWorld("distracted", 3, 4)
    for t in (0.5, 2.0, 4.0):
        a.update(t, state())
        b.update(t, state())
    ba, bb = a.track(0), b.track(0)
    assert np.array_equal(ba.bodies[0].positions, bb.bodies[0].positions)
    assert np.array_equal(a.depth(0, 0, ba).depth, b.depth(0, 0, bb).depth)
    assert load_panda() is load_panda()


def test_drift_and_repositions_never_take_the_wrist_out_of_reach():
    # distracted person 14 of seed 0 drifts and moves far enough to overstretch without the clamp
    for i in (14, *range(0, 50, 7)):
        w = ClosedLoopWorld("distracted", 0, i)
        for k in range(0, 450, 5):
            w.update(0.1 * k, None)  # raises ValueError when an arm cannot reach its wrist


ARM_ON_FOREARM = np.array([0.25, 0.71, -0.077, -1.28, 1.695, 1.726, 0.362])
"""An arm pose whose wrist links cut 2.5 cm into the right forearm of attentive person 0 of
seed 0 as they hold the block out, every other robot shape at least 2.5 cm clear of them: IK
for the TCP at x = 0.72 m, y = 0.34 m, 6 cm over the forearm's axis there, approaching along
+y, so the wrist crosses the forearm and the gripper reaches past it, away from hand and body."""


def _sampled_distance(a1, b1, a2, b2, n: int = 400) -> float:
    u = np.linspace(0.0, 1.0, n)[:, None]
    p, q = a1 + (b1 - a1) * u, a2 + (b2 - a2) * u
    return float(np.linalg.norm(p[:, None] - q[None], axis=2).min())


def test_segment_distances_are_exact():
    from handover.world.robot import point_segment_distances, segment_segment_distances

    rng = np.random.default_rng(3)
    p1, q1, p2, q2 = (rng.normal(size=(12, 3)) for _ in range(4))
    q1[:2], q2[2:4] = p1[:2], p2[2:4]  # points
    q2[4:6] = p2[4:6] + (q1[4:6] - p1[4:6])  # parallel to the first
    d = segment_segment_distances(p1, q1, p2, q2)
    u = np.linspace(0.0, 1.0, 4001)[:, None]
    for i in range(12):
        brute = point_segment_distances(p1[i] + (q1[i] - p1[i]) * u, p2, q2).min(axis=0)
        assert np.all(d[i] <= brute + 1e-12) and np.all(brute - d[i] < 1e-3)  # sampling can only overestimate


def test_a_planted_arm_link_on_the_forearm_is_recorded_and_nobody_flinches():
    """Any robot link touching any part of the person is a HandoverSim contact: the wrist links
    put through the forearm are found (link, part, time), counted once per touch, and, unlike
    the gripper on the hand, make the person neither flinch nor count as a hand contact."""
    w = ClosedLoopWorld("attentive", 0, 0)
    t = w.presenting_since() + 0.6
    w.update(t, state())
    person, parts, _ = w.scene.person_parts()
    arm = robot_primitives(ARM_ON_FOREARM, GRIPPER_WIDTH_MAX)
    forearm = [j for j, p in enumerate(parts) if p == "right forearm"]
    assert len(forearm) == 2
    gap = min(_sampled_distance(arm.cap_a[4], arm.cap_b[4], person.cap_a[j], person.cap_b[j]) - arm.cap_r[4] - person.cap_r[j]
              for j in forearm)
    assert gap < -0.02  # the panda_link5-6 capsule is inside the forearm by 2 cm and more
    assert np.linalg.norm(tcp_pose(ARM_ON_FOREARM)[:3, 3] - w.scene.hand_position("right")) > 0.3
    assert not w.check_contact(t, Q_HOME, GRIPPER_WIDTH_MAX) and not w.touches
    assert not w.check_contact(t + 0.05, ARM_ON_FOREARM, GRIPPER_WIDTH_MAX)  # the gripper is nowhere near the hand
    hits = {(x.link, x.part) for x in w.touches}
    assert ("panda_link5-6", "right forearm") in hits and all(x.t == t + 0.05 for x in w.touches)
    assert {p for _, p in hits} == {"right forearm"}
    assert w.contacts == 0 and w.arm_contacts == len(w.touches)
    assert "person pulled back" not in [e.what for e in w.events] and "robot touched the person" in [e.what for e in w.events]
    n = len(w.touches)
    w.check_contact(t + 0.10, ARM_ON_FOREARM + 1e-3, GRIPPER_WIDTH_MAX)  # still in: the same touch
    assert len(w.touches) == n
    w.check_contact(t + 0.15, Q_HOME, GRIPPER_WIDTH_MAX)  # out, and in again: a new touch
    w.check_contact(t + 0.20, ARM_ON_FOREARM, GRIPPER_WIDTH_MAX)
    assert len(w.touches) == 2 * n and w.arm_contacts == 2 * n and w.summary()["arm_contacts"] == 2 * n


def test_links_and_the_hand_box_touch_the_head_and_torso_ellipsoids_exactly():
    from handover.world.camera import Primitives

    w = ClosedLoopWorld("attentive", 0, 0)
    w.update(w.presenting_since() + 0.6, state())
    person, parts, ells = w.scene.person_parts()
    head, torso = ells.index("head"), ells.index("torso")
    far = np.array([-5.0, 0.0, -5.0])
    T_far = np.eye(4)
    T_far[:3, 3] = far

    def robot(link_a, link_b, box_c=far) -> Primitives:
        a, b = np.tile(far, (6, 1)), np.tile(far + [0.0, 0.0, 0.1], (6, 1))
        a[3], b[3] = link_a, link_b
        return Primitives(a, b, np.full(6, 0.05), np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3)),
                          np.array([box_c, far, far]), np.tile(np.eye(3), (3, 1, 1)), np.tile([0.03, 0.1, 0.033], (3, 1)))

    c, R, r = person.ell_c[head], person.ell_R[head], person.ell_r[head]
    across = R[:, 1] * 0.3
    hits = cl.robot_person_touches(robot(c - across, c + across), T_far, 0.08, person, parts, ells, "right hand")
    assert ("panda_link4", "head") in hits
    over = c + R[:, 2] * (r[2] + 0.05 + 0.01)  # 1 cm over the crown, along the ellipsoid's own axis
    hits = cl.robot_person_touches(robot(over - across, over + across), T_far, 0.08, person, parts, ells, "right hand")
    assert not any(p == "head" for _, p in hits)
    chest = person.ell_c[torso] + person.ell_R[torso][:, 0] * person.ell_r[torso][0]  # on the front of the torso
    hits = cl.robot_person_touches(robot(far, far), T_far, 0.08, person, parts, ells, "right hand")
    assert not hits
    hits = cl.robot_person_touches(robot(far, far, box_c=chest), T_far, 0.08, person, parts, ells, "right hand")
    assert hits == {("panda_hand", "torso")}


def test_the_truth_carries_the_real_block_while_the_person_holds_it():
    w = ClosedLoopWorld("attentive", 0, 3)
    t = w.presenting_since() + 1.0
    w.update(t, state())
    (hand,) = w.truth(0).hands
    assert hand.object_size == pytest.approx(tuple(w.script.pose.block.size)) and hand.object_pose is not None
    w.update(t + 0.1, state(attached=True))
    w.update(t + 0.5, state(attached=True))
    (hand,) = w.truth(0).hands
    assert hand.object_size is None and hand.object_pose is None


def test_a_block_let_go_of_reaches_the_table_in_its_fall_time():
    w = ClosedLoopWorld("attentive", 0, 0)
    t = w.presenting_since() + 1.0
    w.update(t, state())
    w.update(t + 0.1, state(attached=True))
    w.update(t + 0.2, state(attached=True))
    z = float(w.block_pose()[2, 3])
    w.update(t + 0.3, state(attached=False, object_position=(0.5, 0.0, 0.02)))
    assert w.dropped_at == pytest.approx(t + 0.3 + np.sqrt(2 * (z - 0.02) / cl.GRAVITY))


def test_the_persons_parts_are_named_where_they_are():
    from handover.shared.body import JOINTS

    w = ClosedLoopWorld("attentive", 0, 0)
    w.update(w.presenting_since() + 0.6, state())
    person, parts, ells = w.scene.person_parts()
    J = {n: w.scene.joints[i] for i, n in enumerate(JOINTS)}
    assert len(parts) == len(person.cap_r) and len(ells) == len(person.ell_r) == 3 and len(person.box_h) == 0
    idx = {p: [i for i, q in enumerate(parts) if q == p] for p in set(parts)}
    for side in ("left", "right"):
        s = side.upper()
        (up,) = idx[f"{side} upper arm"]
        assert np.allclose(person.cap_a[up], J[f"SHOULDER_{s}"]) and np.allclose(person.cap_b[up], J[f"ELBOW_{s}"])
        fore = idx[f"{side} forearm"]
        assert np.linalg.norm(person.cap_a[fore[0]] - J[f"WRIST_{s}"]) < 0.02 and np.allclose(person.cap_b[fore[1]], J[f"ELBOW_{s}"])
    skin = w.scene.hand_skin("right")
    assert len(idx["right hand"]) == len(skin.r) + len(skin.sphere_r)
    assert np.allclose(person.cap_a[idx["right hand"][:len(skin.r)]], skin.a)
    assert np.allclose(person.ell_c[ells.index("head")], J["HEAD"])
    assert person.ell_c[ells.index("torso")][2] > person.ell_c[ells.index("hip")][2]


def test_a_wrist_is_kept_between_a_folded_and_a_stretched_arm():
    """Flinches, repositions and drift add up; the person's wrist stays where an elbow can put it
    (the full run of session 29 lost a trial to a wrist 5.7 cm from the shoulder)."""
    w = ClosedLoopWorld("attentive", 0, 57)
    for d in (0.0, 0.03, 0.2, 0.4, 2.0):
        T = np.eye(4)
        T[:3, 3] = w._shoulder + d * np.array([0.6, 0.0, -0.8])
        n = float(np.linalg.norm(w._reachable(T)[:3, 3] - w._shoulder))
        assert w._fold - 1e-9 <= n <= w._reach + 1e-9
        if w._fold <= d <= w._reach:
            assert n == pytest.approx(d)
    w.scene = w._compose(0.0)  # composes: the elbow found
