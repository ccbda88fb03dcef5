"""The classifier pipeline end to end on a tiny generated set: data -> train -> ONNX -> card.

The full training run is a documented command (README); here a tiny model trains for a few
steps so every stage runs for real, and the ONNX export is checked against torch.
"""

import json

import numpy as np
import pytest

import torch  # the `train` extra; make test installs it

from handover.services.classifier.training.evaluate import calibration, predict_clouds, score
from handover.services.classifier.features import gravity_aligned, network_inputs
from handover.services.classifier.model import DEFAULT_MODEL, GraspModel, ModelError, card_path, sha256
from handover.services.classifier.training.export import export, load_checkpoint
from handover.services.classifier.training.train import train
from handover.shared.taxonomy import GRASP_CLASSES
from handover.world.dataset import load_dataset, make_dataset


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    make_dataset(root / "data", subjects=2, per_class=2, seed=3, workers=1, progress=False, views_per_take=2)
    summary = train(root / "data", root / "run", epochs=1, batch_size=8, threads=1, progress=False, log=lambda *_: None)
    card = export(root / "run" / "best.pt", root / "model.onnx")
    return root, summary, card


def _torch_logits(model, points, R):
    xyz = np.stack([gravity_aligned(p, r) for p, r in zip(points, R)])
    with torch.no_grad():
        return model(*[torch.from_numpy(a) for a in network_inputs(xyz)]).numpy()


def test_training_writes_checkpoints_history_and_curves(tiny):
    root, summary, _ = tiny
    assert summary["val_subjects"] == [1] and summary["train"] > 0 and summary["val"] > 0
    history = json.loads((root / "run" / "history.json").read_text())
    assert len(history["history"]) == 1 and np.isfinite(history["history"][0]["train_loss"])
    assert (root / "run" / "curves.png").stat().st_size > 1000
    assert (root / "run" / "last.pt").exists()


def test_onnx_matches_torch_on_the_tiny_set(tiny):
    root, _, card = tiny
    _, arrays = load_dataset(root / "data")
    net = GraspModel.load(root / "model.onnx")
    onnx_logits, onnx_pred = predict_clouds(net, arrays["points"], arrays["R_base_camera"])
    torch_model, _ = load_checkpoint(root / "run" / "best.pt")
    ref = _torch_logits(torch_model, arrays["points"], arrays["R_base_camera"])
    assert np.abs(onnx_logits - ref).max() <= 1e-4
    assert np.array_equal(onnx_pred, ref.argmax(1))
    assert card["classes"] == list(GRASP_CLASSES) and card["sha256"] == sha256(root / "model.onnx")


def test_a_model_that_does_not_match_its_card_is_refused(tiny, tmp_path):
    root, _, _ = tiny
    bad = tmp_path / "model.onnx"
    bad.write_bytes((root / "model.onnx").read_bytes())
    card = json.loads(card_path(root / "model.onnx").read_text())
    card_path(bad).write_text(json.dumps(card | {"classes": list(reversed(GRASP_CLASSES))}))
    with pytest.raises(ModelError, match="classes"):
        GraspModel.load(bad)
    card_path(bad).write_text(json.dumps(card))
    bad.write_bytes(bad.read_bytes() + b"\0")
    with pytest.raises(ModelError, match="sha256"):
        GraspModel.load(bad)
    with pytest.raises(ModelError, match="no such model"):
        GraspModel.load(tmp_path / "missing.onnx")


def test_score_counts_confusion_and_detection():
    truth = np.array([0, 0, 5, 6, 1])
    pred = np.array([0, 1, 6, 0, 1])
    r = score(pred, truth)
    assert r["accuracy"] == pytest.approx(2 / 5)
    assert r["detection_rate"]["waiting"] == 1.0  # predicted others: still an empty hand
    assert r["confusion"][0][1] == 1 and r["confusion"][5][6] == 1
    assert r["detection_rate"]["on-open-palm"] == 1.0  # both predicted as holding something
    assert r["detection_rate"]["others"] == 0.0  # predicted on-open-palm: a block that is not there
    assert r["per_class"]["pinch-top"] is None


def test_the_shipped_model_matches_its_card_and_its_checkpoint(tmp_path):
    net = GraspModel.load(DEFAULT_MODEL)  # refuses a file whose hash or classes differ from the card
    card = net.card
    assert card["training"]["val_acc"] >= 0.9
    assert card["accuracy"]["unseen_subjects"]["accuracy"] >= 0.95
    # parity on crops of subjects the model never saw, made here from the same generator
    make_dataset(tmp_path, subjects=[40, 41], per_class=2, seed=0, workers=1, progress=False, views_per_take=2)
    _, arrays = load_dataset(tmp_path)
    logits, pred = predict_clouds(net, arrays["points"], arrays["R_base_camera"])
    torch_model, _ = load_checkpoint(DEFAULT_MODEL.with_suffix(".pt"))
    ref = _torch_logits(torch_model, arrays["points"], arrays["R_base_camera"])
    assert np.abs(logits - ref).max() <= 1e-4 and np.array_equal(pred, ref.argmax(1))


@pytest.mark.parametrize("points_dim,classes,why", [(512, 3, "logits of shape"), (256, 7, "does not run on this build's inputs")])
def test_a_model_whose_card_matches_but_whose_graph_does_not_is_refused_at_load(tmp_path, points_dim, classes, why):
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper

    from handover.services.classifier.arch import INPUT_NAMES

    # a graph with this build's input names whose shapes or class count are not this build's:
    # the logits are the points' mean over the cloud, tiled to ``classes`` columns
    ins = [helper.make_tensor_value_info("points", TensorProto.FLOAT, ["batch", points_dim, 3])]
    ins += [helper.make_tensor_value_info(n, TensorProto.INT64, None) for n in INPUT_NAMES[1:]]
    out = helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["batch", classes])
    reps = helper.make_tensor("reps", TensorProto.INT64, [2], [1, -(-classes // 3)])
    nodes = [helper.make_node("ReduceMean", ["points"], ["m"], axes=[1], keepdims=0),
             helper.make_node("Tile", ["m", "reps"], ["t"]),
             helper.make_node("Slice", ["t", "starts", "ends", "axes"], ["logits"])]
    consts = [reps, helper.make_tensor("starts", TensorProto.INT64, [1], [0]),
              helper.make_tensor("ends", TensorProto.INT64, [1], [classes]), helper.make_tensor("axes", TensorProto.INT64, [1], [1])]
    graph = helper.make_graph(nodes, "not-this-build", ins, [out], initializer=consts)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    bad = tmp_path / "model.onnx"
    onnx.save(model, bad)
    card = json.loads(card_path(DEFAULT_MODEL).read_text())
    card_path(bad).write_text(json.dumps(card | {"sha256": sha256(bad)}))  # the card matches the file
    with pytest.raises(ModelError, match=why) as err:
        GraspModel.load(bad)
    assert str(bad) in str(err.value)


def test_the_expected_calibration_error_is_the_weighted_gap_between_confidence_and_accuracy():
    k = len(GRASP_CLASSES)

    def probs(top, n):
        p = np.full((n, k), (1.0 - top) / (k - 1))
        p[:, 0] = top
        return p

    # 100 crops said with 0.95, of which 95 right: calibrated, ECE 0
    truth = np.array([0] * 95 + [1] * 5)
    assert calibration(probs(0.95, 100), truth)["ece"] == pytest.approx(0.0, abs=1e-12)
    # the same crops said with 0.95 but only 60 right: 0.35 off in the one bin used
    truth = np.array([0] * 60 + [1] * 40)
    r = calibration(probs(0.95, 100), truth)
    assert r["ece"] == pytest.approx(0.35)
    assert r["bins"] == [{"upper": 1.0, "n": 100, "confidence": pytest.approx(0.95), "accuracy": pytest.approx(0.6)}]
    # two bins, weighted by their shares: 3/4 at 0.95 all right, 1/4 at 0.5 all wrong
    p = np.vstack([probs(0.95, 75), probs(0.5, 25)])
    truth = np.array([0] * 75 + [1] * 25)
    assert calibration(p, truth)["ece"] == pytest.approx(0.75 * 0.05 + 0.25 * 0.5)
    assert calibration(np.zeros((0, k)), np.zeros(0, int))["ece"] is None
    with pytest.raises(ValueError, match="must be"):
        calibration(np.zeros((3, k)), np.zeros(2, int))
