"""The executive's back-off rule, kept by the planner: handover.shared.approach_region.

The executive backs off home whenever the TCP is within too_close_m of a hand outside the goal's
approach region; a grasp path that does so is followed, abandoned and planned again until the
trial times out. So grasp requests carry the rule (``PlanRequest.keep_out``) and the planner
only returns paths that keep it."""

import numpy as np
import pytest

from handover.services.planner.core import Planner, keeps_out
from handover.services.planner.handover_scenes import handover_request
from handover.services.planner.kinematics import tcp_pose
from handover.shared.approach_region import breaks_keep_out, in_region
from handover.shared.messages import KeepOut
from handover.shared.settings import PlannerSettings, TaskerSettings
from tests.test_tasker_core import Hand, World

STANDOFF, GRASP = np.array([0.5, 0.0, 0.2]), np.array([0.5, 0.0, 0.3])  # an approach from below
UP = np.array([0.0, 0.0, 1.0])
REGION = dict(cone_deg=20.0, reach_m=0.30, slack_m=0.02, angle_deg=45.0)


def test_the_region_is_the_cone_back_from_the_grasp():
    assert in_region(np.array([0.5, 0.0, 0.05]), UP, STANDOFF, GRASP, **REGION)  # 25 cm back, on the axis
    assert not in_region(np.array([0.5, 0.0, -0.03]), UP, STANDOFF, GRASP, **REGION)  # beyond the reach
    assert not in_region(np.array([0.5, 0.10, 0.2]), UP, STANDOFF, GRASP, **REGION)  # 10 cm off the axis at 10 cm back
    assert in_region(np.array([0.5, 0.05, 0.2]), UP, STANDOFF, GRASP, **REGION)  # 5 cm off: inside 10 tan 20 + 2
    assert not in_region(np.array([0.5, 0.0, 0.2]), np.array([1.0, 0.0, 0.0]), STANDOFF, GRASP, **REGION)  # pointing away


def test_the_rule_is_near_a_hand_and_outside_the_region():
    hand = np.array([[0.5, 0.0, 0.34]])
    beside = np.array([0.5, 0.12, 0.26])  # 13 cm from the hand, 12 cm off the axis
    assert breaks_keep_out(beside, UP, hand, 0.20, STANDOFF, GRASP, **REGION)
    assert not breaks_keep_out(beside, UP, hand, 0.10, STANDOFF, GRASP, **REGION)  # a smaller zone
    assert not breaks_keep_out(np.array([0.5, 0.0, 0.2]), UP, hand, 0.20, STANDOFF, GRASP, **REGION)  # on the approach
    assert not breaks_keep_out(beside, UP, np.zeros((0, 3)), 0.20, STANDOFF, GRASP, **REGION)  # no hand seen


def _breaks(res, ko: KeepOut) -> bool:
    cand = next(c for c in res.candidates if c.index == res.chosen)
    return not keeps_out(res.trajectory.positions, ko, np.array(cand.standoff_pose.position),
                         np.array(cand.grasp_pose.position))


def test_grasp_paths_keep_the_executives_rule_and_without_it_some_do_not():
    rng = np.random.default_rng(5)
    kept, plain = Planner(), Planner(PlannerSettings(keep_out_tries=0))
    checked = broken_without = 0
    for k in range(24):
        req = handover_request(rng, ("lifting", "pinch-top", "pinch-side")[k % 3], budget_s=2.0)
        ko = req.keep_out  # the palm's, with the executive's defaults
        assert ko is not None and ko.radius_m == TaskerSettings().too_close_m
        res = kept.plan(req)
        if res.ok:
            checked += 1
            assert not _breaks(res, ko), f"request {k}: the path breaks the keep-out it was given"
        other = plain.plan(req)  # tries 0: the rule is ignored
        if other.ok and _breaks(other, ko):
            broken_without += 1
    assert checked >= 10, checked
    assert broken_without >= 1, "no path without the rule broke it: the test shows nothing"


def test_a_path_that_starts_near_the_hand_may_leave_but_not_come_back():
    q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785])
    q1 = q0 + np.array([0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    p0 = tcp_pose(q0)[:3, 3]
    C = (p0 + [0.0, 0.0, 0.5], p0 + [0.0, 0.0, 0.6])  # standoff and grasp: the region is far away
    ko = KeepOut(hands=[tuple(p0 + [0.0, 0.0, 0.05])], radius_m=0.2, **REGION)
    assert keeps_out(np.stack([q0, q1]), ko, *C)  # leaves the zone it started in
    assert not keeps_out(np.stack([q0, q1, q0]), ko, *C)  # and comes back: the executive would back off
    assert keeps_out(np.stack([q1, q1 + [0.3, 0, 0, 0, 0, 0, 0]]), ko, *C)  # never near


def test_the_executive_sends_its_rule_with_every_grasp_request():
    s = TaskerSettings(too_close_m=0.18, approach_cone_deg=25.0)
    w = World(Planner(), [Hand()], settings=s)
    assert w.run(8.0, until=lambda w: any(r.kind == "grasp" for r in w.requests))
    req = next(r for r in w.requests if r.kind == "grasp")
    ko = req.keep_out
    assert ko is not None and ko.radius_m == 0.18 and ko.cone_deg == 25.0
    assert (ko.reach_m, ko.slack_m, ko.angle_deg) == (s.approach_reach_m, s.approach_slack_m, s.approach_angle_deg)
    palm = np.asarray(Hand().frames()[0].hand_position)
    assert min(np.linalg.norm(np.asarray(h) - palm) for h in ko.hands) < 0.02  # the hand it sees
