"""Temperature scaling of the classifier (issue 19): the card's temperature reaches every probability
the model gives, the fit finds a known temperature, a bad one is refused by file, and
``handover classifier calibrate`` writes the card (or, with --dry-run, does not)."""

import json
import math
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from handover.cli import app
from handover.services.classifier.core import Classifier
from handover.services.classifier.model import DEFAULT_MODEL, GraspModel, ModelError, card_path, entropy, sha256, softmax
from handover.services.classifier.training.calibrate import CalibrationError, fit_temperature, golden_section, nll
from handover.services.classifier.training.evaluate import evaluate_dataset
from handover.shared.feed import open_feed
from handover.world.dataset import make_dataset

FEED = DEFAULT_MODEL.parents[1] / "data" / "hold-pinch-side.mcap"


def _copy(tmp_path, name="model", **card_update):
    """The shipped .onnx and its card under tmp_path, the card with ``card_update`` (a value of None
    removes the key): the shipped files are never written by these tests."""
    onnx = tmp_path / f"{name}.onnx"
    shutil.copyfile(DEFAULT_MODEL, onnx)
    card = json.loads(card_path(DEFAULT_MODEL).read_text())
    for k, v in card_update.items():
        if v is None:
            card.pop(k, None)
        else:
            card[k] = v
    card_path(onnx).write_text(json.dumps(card, indent=1))
    return onnx


@pytest.fixture(scope="module")
def recording():
    with open_feed(FEED) as reader:
        return list(reader.frames())[:6]


def test_a_card_without_a_temperature_loads_as_the_network_is(tmp_path):
    net = GraspModel.load(_copy(tmp_path, temperature=None, calibration=None))
    assert net.temperature == 1.0
    z = np.array([[2.0, -1.0, 0.5, 0, 0, 0, 0]])
    np.testing.assert_array_equal(net.probabilities(z), softmax(z))


def test_the_temperature_sharpens_the_core_s_probabilities_and_keeps_its_labels(tmp_path, recording):
    """The running core reads the card's temperature (through GraspModel.logits), not only evaluation:
    the same frames at T = 0.5 give softmax(network logits / 0.5), the same labels, a lower entropy."""
    plain = Classifier(GraspModel.load(_copy(tmp_path, "plain", temperature=1.0)))
    sharp_model = GraspModel.load(_copy(tmp_path, "sharp", temperature=0.5))
    sharp = Classifier(sharp_model)
    seen = 0
    for f in recording:
        a = {e.side: e for e in plain.classify(f.depth, f.body, f.info)}
        b = {e.side: e for e in sharp.classify(f.depth, f.body, f.info)}
        for side, ea in a.items():
            eb = b[side]
            if ea.status != "ok":
                continue
            seen += 1
            pa, pb = np.array(ea.probabilities), np.array(eb.probabilities)
            assert eb.label == ea.label and pb.argmax() == pa.argmax()
            # log p at T=1 is the network's logits up to a constant: at T=0.5 they are doubled
            np.testing.assert_allclose(pb, softmax(2.0 * np.log(pa)), rtol=1e-4, atol=1e-6)
            assert pb.max() >= pa.max() - 1e-9 and eb.entropy <= ea.entropy + 1e-9
            assert eb.entropy == pytest.approx(float(entropy(pb[None])[0]), abs=1e-6)
    assert seen >= 6
    z = np.random.default_rng(0).normal(0, 3, (50, 7))
    np.testing.assert_allclose(sharp_model.probabilities(z), softmax(z / 0.5))
    assert (sharp_model.probabilities(z).argmax(1) == z.argmax(1)).all()


@pytest.mark.parametrize("bad", [0, -0.7, float("nan"), float("inf"), "0.7", True, None])
def test_a_bad_temperature_is_refused_with_the_card_named(tmp_path, bad):
    onnx = _copy(tmp_path)
    card = json.loads(card_path(onnx).read_text())
    card["temperature"] = bad  # None: a JSON null, written by hand
    card_path(onnx).write_text(json.dumps(card))  # nan and inf as NaN / Infinity, as json reads them
    with pytest.raises(ModelError, match="temperature") as err:
        GraspModel.load(onnx)
    assert str(card_path(onnx)) in str(err.value) and "> 0" in str(err.value)


@pytest.mark.parametrize("t_true", [0.6, 1.0, 1.8])
def test_the_fit_recovers_a_known_temperature(t_true):
    """Labels drawn from softmax(z / t_true): the maximum-likelihood temperature of z is t_true, to
    the sampling error of 20,000 draws (about 1 %)."""
    rng = np.random.default_rng(int(t_true * 10))
    z = rng.normal(0, 2.5, (20_000, 7))
    p = softmax(z / t_true)
    truth = (rng.random((len(z), 1)) > np.cumsum(p, axis=1)).sum(axis=1)
    t = fit_temperature(z, truth)
    assert t == pytest.approx(t_true, rel=0.03)
    assert nll(z, truth, t) <= min(nll(z, truth, t * 1.05), nll(z, truth, t / 1.05))


def test_golden_section_finds_the_minimum_of_a_unimodal_function():
    assert golden_section(lambda x: (x - 0.37) ** 2, -5, 5) == pytest.approx(0.37, abs=1e-5)
    assert golden_section(lambda x: abs(x + 2.0), -3, 1) == pytest.approx(-2.0, abs=1e-5)


def test_crops_that_cannot_pin_a_temperature_down_are_refused():
    # every crop right by a wide margin: the likelihood grows all the way to T -> 0
    z = np.zeros((40, 7))
    truth = np.arange(40) % 7
    z[np.arange(40), truth] = 9.0
    with pytest.raises(CalibrationError, match="end of the range"):
        fit_temperature(z, truth)
    with pytest.raises(CalibrationError, match="no crops"):
        fit_temperature(np.zeros((0, 7)), np.zeros(0, int))
    with pytest.raises(CalibrationError, match="finite"):
        fit_temperature(np.full((3, 7), np.nan), np.zeros(3, int))


@pytest.fixture(scope="module")
def crops(tmp_path_factory):
    """Small datasets of unseen subjects for the CLI: subject 10 at 8 crops per class holds crops the
    shipped model gets wrong (so the likelihood has an interior maximum in T), subject 11 is another
    set to check on, subject 0 is a training subject."""
    root = tmp_path_factory.mktemp("crops")
    make_dataset(root / "fit", subjects=[10], per_class=8, seed=0, workers=1, progress=False)
    make_dataset(root / "check", subjects=[11], per_class=4, seed=0, workers=1, progress=False, views_per_take=4)
    make_dataset(root / "train", subjects=[0], per_class=1, seed=0, workers=1, progress=False, views_per_take=1)
    return root


def test_calibrate_writes_the_temperature_into_the_card_and_dry_run_does_not(tmp_path, crops):
    onnx = _copy(tmp_path, temperature=None, calibration=None)
    original = card_path(onnx).read_bytes()
    runner = CliRunner()
    args = ["classifier", "calibrate", "--data", str(crops / "fit"), "--check", str(crops / "check"), "--model", str(onnx), "--json"]

    dry = runner.invoke(app, [*args, "--dry-run"])
    assert dry.exit_code == 0, dry.output
    assert card_path(onnx).read_bytes() == original
    r = json.loads(dry.stdout)
    assert r["written"] is None and 0.3 < r["temperature"] < 1.0  # the shipped model is underconfident
    for key in ("fit", "check"):
        assert r[key]["after"]["accuracy"] == r[key]["before"]["accuracy"]  # the argmax does not move
        assert r[key]["after"]["temperature"] == r["temperature"] and r[key]["before"]["temperature"] == 1.0
    assert r["fit"]["after"]["nll"] < r["fit"]["before"]["nll"]  # the fit's own objective
    assert r["fit"]["source"]["subjects"] == [10] and r["check"]["source"]["subjects"] == [11]

    wet = runner.invoke(app, args)
    assert wet.exit_code == 0, wet.output
    w = json.loads(wet.stdout)
    assert w["temperature"] == pytest.approx(r["temperature"], rel=1e-9) and w["written"] == str(card_path(onnx))
    card, before = json.loads(card_path(onnx).read_text()), json.loads(original)
    assert card["temperature"] == w["temperature"] and card["sha256"] == sha256(onnx)
    assert card["calibration"]["fit"]["ece_after"] == pytest.approx(w["fit"]["after"]["ece"])
    assert {k: v for k, v in card.items() if k not in ("temperature", "calibration")} == before  # every other field kept
    net = GraspModel.load(onnx)
    assert net.temperature == w["temperature"]
    # evaluation reads the card's temperature: its ECE is the fit's "after"
    assert evaluate_dataset(net, crops / "fit")["calibration"]["ece"] == pytest.approx(w["fit"]["after"]["ece"], abs=1e-9)

    # refitting starts from the network's logits, not from the calibrated ones: the same temperature
    again = json.loads(runner.invoke(app, [*args, "--dry-run"]).stdout)
    assert again["temperature"] == pytest.approx(w["temperature"], rel=1e-9)
    assert again["fit"]["before"]["temperature"] == w["temperature"]


def test_calibrate_refuses_training_subjects_and_a_check_set_that_overlaps(tmp_path, crops):
    onnx = _copy(tmp_path)
    original = card_path(onnx).read_bytes()
    runner = CliRunner()
    out = runner.invoke(app, ["classifier", "calibrate", "--data", str(crops / "train"), "--model", str(onnx)])
    assert out.exit_code == 2 and "training subjects" in out.output and "[0]" in out.output
    out = runner.invoke(app, ["classifier", "calibrate", "--data", str(crops / "fit"), "--check", str(crops / "fit"), "--model", str(onnx)])
    assert out.exit_code == 2 and "also in" in out.output
    assert card_path(onnx).read_bytes() == original
    assert math.isfinite(GraspModel.load(onnx).temperature)
