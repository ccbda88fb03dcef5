"""The shipped classifier at run time: an ONNX file, its model card, and onnxruntime.

The card (JSON beside the .onnx) says what the file is: the classes in output order, the input
names and shapes, the crop radius and point count, how it was trained and how well it did, and
the file's sha256. Loading refuses a file whose hash or classes do not match its card, so the
service never runs a model against the wrong taxonomy.

The card may also carry a ``temperature`` (absent: 1.0, the network as trained), fitted on crops
of held-out subjects by ``handover classifier calibrate``
(handover.services.classifier.training.calibrate). :meth:`GraspModel.logits` divides the
network's logits by it, so every probability taken from the model (the running classifier core,
evaluation, the bench) is the calibrated one: the executive's entropy gate reads the top
probability and the entropy as if a 0.9 were right nine times in ten, and the network as trained
is not (it is underconfident on unseen subjects). A temperature does not change the argmax, so
the labels, the accuracy and the measured block are those of the network as trained. It lives
in the card, not in the .onnx, so recalibrating leaves the file and its sha256 alone.

onnxruntime runs on one intra-op thread with spinning off: the service shares two cores with
the sampler and the bus, and a spinning pool steals the core the sampler needs.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from handover.services.classifier.arch import INPUT_NAMES, N_POINTS
from handover.shared.taxonomy import GRASP_CLASSES

DEFAULT_MODEL = Path(__file__).resolve().parents[2] / "models" / "grasp_pointnet2.onnx"


class ModelError(RuntimeError):
    """The model file or its card is missing, corrupt or does not match this build."""


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def card_path(model_path: Path) -> Path:
    return Path(model_path).with_suffix(".json")


DEFAULT_TEMPERATURE = 1.0
"""The temperature of a card without one: the network's logits as they are (older cards)."""


def card_temperature(card: dict, where: Path | str) -> float:
    """The card's ``temperature``, checked: a finite number > 0 (1.0 when absent). Why so strict:
    a zero, negative, infinite or NaN temperature turns every probability into NaN, a one-hot or
    the inverse ranking, and the entropy gate would then pass or hold everything without a word;
    a bool or a string is a hand-edited card gone wrong. ``where`` (the card's file) is named in
    the error."""
    t = card.get("temperature", DEFAULT_TEMPERATURE)
    if isinstance(t, bool) or not isinstance(t, (int, float)) or not np.isfinite(t) or t <= 0:
        raise ModelError(f"{where}: temperature {t!r} must be a finite number > 0 "
                         f"(refit it with handover classifier calibrate, or remove it for {DEFAULT_TEMPERATURE})")
    return float(t)


def softmax(logits: np.ndarray) -> np.ndarray:
    z = logits - logits.max(axis=-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=-1, keepdims=True)


def entropy(p: np.ndarray) -> np.ndarray:
    """Shannon entropy in nats of each row of probabilities."""
    return -(p * np.log(np.clip(p, 1e-12, 1.0))).sum(axis=-1)


def _dry_run(path: Path, session) -> None:
    """One forward pass on a cloud of this build's shape: a model whose card matches but whose
    graph does not (other input shapes, another class count) is refused at load, with its
    name, instead of loading and crashing the classifier on the first frame."""
    from handover.services.classifier.features import network_inputs

    cloud = np.random.default_rng(0).uniform(-0.5, 0.5, (1, N_POINTS, 3)).astype(np.float32)
    try:
        out = session.run(None, dict(zip(INPUT_NAMES, network_inputs(cloud))))[0]
    except Exception as exc:  # onnxruntime's own types: shape, type or name mismatches
        raise ModelError(f"{path}: does not run on this build's inputs ({' '.join(str(exc).split())[:300]})") from exc
    if np.shape(out) != (1, len(GRASP_CLASSES)):
        raise ModelError(f"{path}: gives logits of shape {list(np.shape(out))}, not [1, {len(GRASP_CLASSES)}]")


@dataclass
class GraspModel:
    """An onnxruntime session over the classifier and its card, with the card's temperature."""

    path: Path
    card: dict
    session: object
    temperature: float = DEFAULT_TEMPERATURE

    @classmethod
    def load(cls, path: Path | str = DEFAULT_MODEL, threads: int = 1) -> GraspModel:
        import onnxruntime as ort

        path = Path(path)
        if not path.is_file():
            raise ModelError(f"{path}: no such model file (train and export one: handover classifier train / export)")
        cpath = card_path(path)
        try:
            card = json.loads(cpath.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ModelError(f"{cpath}: model card missing or not JSON ({exc})") from exc
        digest = sha256(path)
        if card.get("sha256") != digest:
            raise ModelError(f"{path}: sha256 {digest[:12]}... does not match its card ({str(card.get('sha256'))[:12]}...)")
        if tuple(card.get("classes", ())) != GRASP_CLASSES:
            raise ModelError(f"{path}: classes {card.get('classes')} are not this build's {list(GRASP_CLASSES)}")
        if card.get("n_points") != N_POINTS or tuple(card.get("input_names", ())) != INPUT_NAMES:
            raise ModelError(f"{path}: input spec (n_points {card.get('n_points')}, inputs {card.get('input_names')}) is not this build's")
        temperature = card_temperature(card, cpath)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        try:
            session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own types for corrupt files
            raise ModelError(f"{path}: onnxruntime cannot load it ({exc})") from exc
        _dry_run(path, session)
        return cls(path, card, session, temperature)

    def network_logits(self, inputs: list[np.ndarray]) -> np.ndarray:
        """The network's own logits (B, classes) for network inputs from features.network_inputs,
        before the temperature: what the ONNX file computes (and the torch checkpoint agrees
        with), and what a temperature is fitted on."""
        return self.session.run(None, dict(zip(INPUT_NAMES, inputs)))[0]

    def scale(self, network_logits: np.ndarray) -> np.ndarray:
        """The calibrated logits of the network's logits: divided by the card's temperature. The one
        place the temperature is applied: :meth:`logits` (the classifier core's input to softmax)
        and :meth:`probabilities` (evaluation's) both go through it."""
        return np.asarray(network_logits) / np.asarray(self.temperature, dtype=np.asarray(network_logits).dtype)

    def logits(self, inputs: list[np.ndarray]) -> np.ndarray:
        """Calibrated logits (B, classes) for network inputs from features.network_inputs: the
        network's divided by the card's temperature, so that ``softmax`` of them gives the
        probabilities the entropy gate reads. Same argmax as the network's."""
        return self.scale(self.network_logits(inputs))

    def probabilities(self, network_logits: np.ndarray) -> np.ndarray:
        """Calibrated class probabilities (float64) of the network's logits (``network_logits``)."""
        return softmax(self.scale(np.asarray(network_logits, dtype=np.float64)))
