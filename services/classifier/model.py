"""The shipped classifier at run time: an ONNX file, its model card, and onnxruntime.

The card (JSON beside the .onnx) says what the file is: the classes in output order, the input
names and shapes, the crop radius and point count, how it was trained and how well it did, and
the file's sha256. Loading refuses a file whose hash or classes do not match its card, so the
service never runs a model against the wrong taxonomy.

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
    """An onnxruntime session over the classifier and its card."""

    path: Path
    card: dict
    session: object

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
        return cls(path, card, session)

    def logits(self, inputs: list[np.ndarray]) -> np.ndarray:
        """Raw logits (B, classes) for network inputs from features.network_inputs."""
        return self.session.run(None, dict(zip(INPUT_NAMES, inputs)))[0]
