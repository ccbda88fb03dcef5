"""Temperature scaling (Guo et al., ICML 2017): one number that makes the probabilities mean what they say.

Why. The executive's entropy gate (TaskerSettings ``gate_entropy_max``, ``gate_top_min``) reads
the top probability and the entropy of the classifier's probabilities as if they were calibrated:
a 0.9 right nine times in ten. The network as trained is underconfident on subjects it never saw
(the expected calibration error, training.evaluate.calibration, is about 0.04: crops it calls 0.96
are right 99.9 % of the time). Dividing the logits by one temperature T (T < 1 sharpens, T > 1
softens) fixes most of that without touching the ranking of the classes, so the labels, the
accuracy and everything downstream of the argmax stay as they are.

How. T minimises the mean negative log-likelihood of the true class over the crops of held-out
subjects (never the training ones: the network is overconfident on what it was fitted to, and a
temperature fitted there would undo nothing). The NLL is convex in 1/T, hence unimodal in log T,
so a golden-section search on log T over [T_MIN, T_MAX] finds it without derivatives or torch. A
minimum at a bound means the crops cannot pin T down (all of them right by a wide margin: the
NLL falls all the way to T -> 0), and is refused rather than written.

Where it goes. The temperature is written into the model card (``temperature``, and the fit's
figures under ``calibration``), never into the .onnx, so the card's sha256 of the file stays
valid; GraspModel applies it (handover.services.classifier.model). Fit on one set of unseen
subjects and judge on another (``check``): the ECE on a set the fit never saw is the figure that
counts.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from handover.services.classifier.model import GraspModel, card_path, card_temperature, softmax
from handover.services.classifier.training.evaluate import calibration, confidence_spread, predict_clouds

T_MIN, T_MAX = 0.05, 20.0
"""The temperatures searched. Far wider than any sane fit (0.5-2): a fit near either end is refused."""
TOL_LOG_T = 1e-6
"""Golden-section stops when the bracket on log T is this narrow (T to ~1e-6 relative)."""


class CalibrationError(ValueError):
    """The crops cannot calibrate this model: training subjects among them, too few, or no interior fit."""


def _logsumexp(z: np.ndarray) -> np.ndarray:
    m = z.max(axis=1, keepdims=True)
    return (m + np.log(np.exp(z - m).sum(axis=1, keepdims=True)))[:, 0]


def nll(logits: np.ndarray, truth: np.ndarray, temperature: float = 1.0) -> float:
    """Mean negative log-likelihood (nats) of the true classes under softmax(logits / temperature),
    computed through log-sum-exp so that confident crops do not underflow to log(0)."""
    z = np.asarray(logits, dtype=np.float64) / float(temperature)
    truth = np.asarray(truth, dtype=np.int64)
    return float(np.mean(_logsumexp(z) - z[np.arange(len(truth)), truth]))


def golden_section(f, lo: float, hi: float, tol: float = TOL_LOG_T) -> float:
    """The minimiser of a unimodal ``f`` on [lo, hi] by golden-section search: each step keeps the
    part of the bracket that must hold the minimum, shrinking it by 0.618, with one new evaluation
    of ``f``. No derivative, no starting guess, no step size to tune."""
    inv_phi = (math.sqrt(5.0) - 1.0) / 2.0
    a, b = float(lo), float(hi)
    c, d = b - inv_phi * (b - a), a + inv_phi * (b - a)
    fc, fd = f(c), f(d)
    while b - a > tol:
        if fc <= fd:
            b, d, fd = d, c, fc
            c = b - inv_phi * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + inv_phi * (b - a)
            fd = f(d)
    return (a + b) / 2.0


def fit_temperature(logits: np.ndarray, truth: np.ndarray, t_min: float = T_MIN, t_max: float = T_MAX) -> float:
    """The temperature minimising :func:`nll` of the network's ``logits`` (N, classes) against the
    true class indices, searched on log T in [t_min, t_max] (see the module docstring). Raises
    CalibrationError for no crops, non-finite logits, or a minimum at either end of the range."""
    logits = np.asarray(logits, dtype=np.float64)
    truth = np.asarray(truth, dtype=np.int64)
    if logits.ndim != 2 or len(logits) != len(truth):
        raise CalibrationError(f"logits {logits.shape} must be (N, classes) for {len(truth)} true labels")
    if len(truth) == 0:
        raise CalibrationError("no crops to fit a temperature on")
    if not np.isfinite(logits).all():
        raise CalibrationError("the logits are not all finite")
    lo, hi = math.log(t_min), math.log(t_max)
    log_t = golden_section(lambda s: nll(logits, truth, math.exp(s)), lo, hi)
    if min(log_t - lo, hi - log_t) < 1e-3:
        raise CalibrationError(f"the negative log-likelihood is least at the end of the range searched "
                               f"(T = {math.exp(log_t):.4g}, range {t_min}-{t_max}): these crops cannot pin a temperature "
                               "down (all right by a wide margin, or all wrong); fit on more, harder crops of unseen subjects")
    return float(math.exp(log_t))


def _figures(logits: np.ndarray, truth: np.ndarray, temperature: float) -> dict:
    probs = softmax(np.asarray(logits, dtype=np.float64) / temperature)
    return {"temperature": float(temperature), "ece": calibration(probs, truth)["ece"], "nll": nll(logits, truth, temperature),
            "accuracy": float((probs.argmax(axis=1) == truth).mean()), "spread": confidence_spread(probs)}


def _training_subjects(card: dict) -> set[int]:
    params = (card.get("training") or {}).get("data_parameters") or {}
    return {int(s) for s in params.get("subjects") or ()}


def _dataset_crops(model: GraspModel, data_dir: Path) -> dict:
    """The network's logits (before any temperature) and the truth of every crop of a dataset, with
    where they came from. Refuses a dataset that holds any of the model's training subjects."""
    from handover.world.dataset import load_dataset

    data_dir = Path(data_dir)
    try:
        manifest, arrays = load_dataset(data_dir)
    except (OSError, ValueError, KeyError, json.JSONDecodeError) as exc:
        raise CalibrationError(f"{data_dir}: not a dataset of hand crops ({exc})") from exc
    subjects = sorted(int(s) for s in np.unique(arrays["subject"]))
    seen = sorted(_training_subjects(model.card) & set(subjects))
    if seen:
        raise CalibrationError(f"{data_dir}: subjects {seen} are among the model's training subjects "
                               f"({sorted(_training_subjects(model.card))}, its card's training.data_parameters); "
                               "fit and check on subjects it never saw")
    logits, _ = predict_clouds(model, arrays["points"], arrays["R_base_camera"])
    source = {"data": str(data_dir), "subjects": subjects, "seed": manifest.get("seed"), "per_class": manifest.get("per_class")}
    if subjects and subjects == list(range(subjects[0], subjects[-1] + 1)):
        source["dataset"] = (f"handover world dataset --out {data_dir.name} --subjects {len(subjects)} --first-subject {subjects[0]} "
                             f"--per-class {manifest.get('per_class')} --seed {manifest.get('seed')}")
    return {"logits": logits.astype(np.float64), "truth": arrays["label"].astype(np.int64), "source": source}


def calibrate(model: GraspModel, data_dir: Path, check_dir: Path | None = None) -> dict:
    """Fit the temperature on the crops of ``data_dir`` and report, on it and on ``check_dir`` (another
    set of unseen subjects, the figure that counts), the ECE, NLL, accuracy and confidence spread at
    the card's current temperature (``before``) and at the fitted one (``after``). Writes nothing."""
    fit = _dataset_crops(model, data_dir)
    t = fit_temperature(fit["logits"], fit["truth"])
    out = {"temperature": t, "temperature_before": model.temperature, "method": "temperature scaling, NLL by golden-section on log T",
           "fit": {"source": fit["source"], "n": len(fit["truth"]),
                   "before": _figures(fit["logits"], fit["truth"], model.temperature), "after": _figures(fit["logits"], fit["truth"], t)}}
    if check_dir is not None:
        chk = _dataset_crops(model, check_dir)
        overlap = sorted(set(chk["source"]["subjects"]) & set(fit["source"]["subjects"]))
        if overlap:
            raise CalibrationError(f"{check_dir}: subjects {overlap} are also in {data_dir}; check on subjects the fit never saw")
        out["check"] = {"source": chk["source"], "n": len(chk["truth"]),
                        "before": _figures(chk["logits"], chk["truth"], model.temperature), "after": _figures(chk["logits"], chk["truth"], t)}
    return out


def _card_entry(result: dict) -> dict:
    """What the card keeps of a fit: the temperature, how it was fitted, and per set its source and
    ECE / NLL / accuracy before and after (the spreads stay in the command's output)."""
    entry = {"temperature": result["temperature"], "method": result["method"]}
    for key in ("fit", "check"):
        if key in result:
            r = result[key]
            entry[key] = {"source": r["source"], "n": r["n"],
                          **{f"{m}_{w}": r[w][m] for w in ("before", "after") for m in ("ece", "nll", "accuracy")}}
    return entry


def write_temperature(model_path: Path, result: dict, command: str | None = None) -> Path:
    """Write the fitted temperature (and the fit's record, under ``calibration``) into the model's
    card, keeping every other field as the file has it; the .onnx is not touched, so the card's
    sha256 stays valid. The card is re-read from disk (not the loaded copy) so nothing written to
    it since loading is lost; the temperature is checked as the loader checks it, and the new
    card replaces the old one in one rename, so a crash leaves one or the other whole."""
    cpath = card_path(model_path)
    card = json.loads(cpath.read_text())
    card["temperature"] = float(result["temperature"])
    card_temperature(card, cpath)  # never write a card the model would refuse
    entry = _card_entry(result)
    if command:
        entry["command"] = command
    card["calibration"] = entry
    tmp = cpath.with_name(cpath.name + ".tmp")
    tmp.write_text(json.dumps(card, indent=1))
    tmp.replace(cpath)
    return cpath
