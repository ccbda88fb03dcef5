"""Each answer of the planner and the classifier follows from its own input, not from what the
process served before (shared/seeding.py): the closed-loop bench's trials then do not depend on
which trials a worker ran first."""

import numpy as np

from handover.services.classifier.core import Classifier
from handover.services.classifier.model import DEFAULT_MODEL, GraspModel
from handover.services.planner.core import Planner
from handover.services.planner.handover_scenes import handover_request
from handover.shared.feed import open_feed
from handover.shared.seeding import derive_seed

FEED = DEFAULT_MODEL.parents[1] / "data" / "hold-pinch-side.mcap"


def test_derived_seeds_are_stable_and_tell_inputs_apart():
    assert derive_seed(0, "plan-grasp-3", 1_500_000_000) == derive_seed(0, "plan-grasp-3", 1_500_000_000)
    seeds = {derive_seed(b, rid, t) for b in (0, 1) for rid in ("a", "b") for t in (0, 1)}
    assert len(seeds) == 8 and all(0 <= s < 2**63 for s in seeds)


def test_a_frame_is_classified_the_same_whatever_came_before():
    with open_feed(FEED) as reader:
        seq = list(reader.frames())
    info, last = seq[-1].info, seq[-1]
    model = GraspModel.load(DEFAULT_MODEL)
    fresh = Classifier(model).classify(last.depth, last.body, info)
    warm = Classifier(model)
    for f in seq[:-1]:
        warm.classify(f.depth, f.body, info)
    after = warm.classify(last.depth, last.body, info)
    for a, b in zip(fresh, after):
        assert a.status == b.status == "ok" or a.side != "right"
        assert a.probabilities == b.probabilities and a.object_pose == b.object_pose


def test_a_plan_request_is_answered_the_same_whatever_came_before():
    # a block at the edge of the arm's reach, high up: every candidate's IK runs out of seeds,
    # random ones among them, and says the best residual it reached, which depends on every
    # seed drawn
    req = handover_request(np.random.default_rng(3), "pinch-side", request_id="edge")
    edge = req.object_pose.model_copy(update={"position": (0.9, 0.0, 0.8)})
    req = req.model_copy(update={"object_pose": edge, "hand_pose": req.hand_pose.model_copy(update={"position": (0.95, 0.0, 0.8)}),
                                 "obstacles": [o for o in req.obstacles if o.name not in ("block", "hand")]})
    answer = Planner().plan(req)
    warm = Planner()
    for k in range(3):
        warm.plan(handover_request(np.random.default_rng(10 + k), "lifting", request_id=f"other-{k}"))
    again = warm.plan(req)
    assert not answer.ok and sum("best residual" in c.detail for c in answer.candidates) >= 10
    # the same reasons, candidate by candidate, as far as both got within their time budget
    # (a loaded machine may stop one of them earlier)
    done = [(a.detail, b.detail) for a, b in zip(answer.candidates, again.candidates)
            if "time budget" not in a.detail + b.detail]
    assert len(done) >= 10 and all(a == b for a, b in done)
