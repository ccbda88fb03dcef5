"""Handover episodes: a person presents a block over the table, and the feed that records it.

An episode is a script of segments for one subject (never one the classifier trained on) and
one hand: rest at the side, bring the block over the table, hold it (with a few millimetres of
natural sway), move it, change the grasp, take the hand back and walk away. Each frame at
30 fps composes the scene, tracks it with a stateful body tracker (its misplacements last
several frames, as the real tracker's do) and renders the full depth frame with the Kinect's
noise. ``record`` writes it as a feed in the MCAP format of docs/architecture.md, with ``/handover/truth``.

The camera is fixed for an episode, on the robot's side of the table and off to one side,
looking at the handover zone, so the arm reaching from the base does not stand between it and
the hand. Frames render in parallel; every frame's noise comes from its own seed, so the bytes
do not depend on the number of workers.
"""

from __future__ import annotations

import math
import multiprocessing as mp
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from handover.shared.geometry import matrix_pose, quat_matrix, quat_xyzw
from handover.shared.messages import CameraInfo, DepthFrame, Truth, TruthHand
from handover.shared.taxonomy import HOLDING_CLASSES
from handover.world.camera import NFOV_UNBINNED, depth_mode
from handover.world.hand import HandModel, subject
from handover.world.poses import sample_pose
from handover.world.scene import HandState, Person, Scene, compose, look_at, place_hand, rest_wrist
from handover.world.tracker import BodyTracker, body_frame, track_scene

FPS = 30
EPISODE_SUBJECT_BASE = 100
"""Episode subjects are drawn as index 100 + k of the population: the dataset's are 0..N."""
CAMERA_POSITION = (0.0, -0.45, 0.62)
CAMERA_TARGET = (0.55, 0.0, 0.25)
HANDOVER_X = 0.55
"""Base x of the palm when held out: well inside the Panda's reach, over the table."""
PALM_AHEAD_M = 0.30
"""How far in front of the shoulder the person holds the palm."""
REACH_FRACTION = 0.85
PALM_Z_RANGE = (0.20, 0.45)
SWAY_M = 0.003


@dataclass(frozen=True)
class Segment:
    """One part of the script: over ``duration`` s the palm goes from ``start`` to ``end``
    (None = resting at the side) holding ``label``; the person stands at ``person``."""

    duration: float
    label: str
    start: tuple[float, float, float] | None
    """Palm offset (m) from the subject's handover point, or None: the hand rests at the side."""
    end: tuple[float, float, float] | None
    person: tuple[float, float] = (0.0, 0.0)
    """Offset (m) from where this subject stands to hand over (see ``handover_point``)."""
    person_end: tuple[float, float] | None = None


def _zone(dx=0.0, dy=0.0, dz=0.0) -> tuple[float, float, float]:
    return (dx, dy, dz)


def _present(label: str, hold: float) -> list[Segment]:
    return [Segment(0.5, label, None, None), Segment(1.0, label, None, _zone()), Segment(hold, label, _zone(), _zone())]


SCENARIOS: dict[str, Callable[[], list[Segment]]] = {
    **{f"present-{c}": (lambda c=c: _present(c, 6.0)) for c in HOLDING_CLASSES},
    "hand-moves": lambda: _present("pinch-side", 2.5)
    + [Segment(1.0, "pinch-side", _zone(), _zone(dx=0.03, dy=0.15, dz=0.05)), Segment(3.0, "pinch-side", _zone(dx=0.03, dy=0.15, dz=0.05), _zone(dx=0.03, dy=0.15, dz=0.05))],
    "grasp-changes": lambda: _present("on-open-palm", 3.0) + [Segment(4.0, "pinch-top", _zone(), _zone())],
    "empty-waiting": lambda: _present("waiting", 6.0),
    "walks-away": lambda: _present("lifting", 2.5)
    + [Segment(1.0, "lifting", _zone(), None), Segment(2.5, "lifting", None, None, (0.0, 0.0), (1.4, 1.6))],
}
"""The recordable scenarios by name."""


def scenario(name: str) -> list[Segment]:
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; expected one of {', '.join(SCENARIOS)}")
    return SCENARIOS[name]()


def handover_point(subj, side: str) -> tuple[np.ndarray, float]:
    """Where this subject holds the palm out (base frame) and where they stand (base x).

    The palm is ``PALM_AHEAD_M`` in front of the shoulder at ``REACH_FRACTION`` of the arm's
    length (a comfortable, bent-elbow offer), over the table at ``HANDOVER_X``.
    """
    from handover.world.hand import BodyDims
    from handover.world.scene import TABLE_HEIGHT

    d = BodyDims.of(subj)
    reach = REACH_FRACTION * (d.upper_arm + d.forearm)
    drop = math.sqrt(max(reach * reach - PALM_AHEAD_M**2, 0.0))
    z = float(np.clip(d.shoulder_height - TABLE_HEIGHT - drop, *PALM_Z_RANGE))
    y = d.shoulder_half_width * 0.5 if side == "right" else -d.shoulder_half_width * 0.5  # facing the robot: their right is +y
    return np.array([HANDOVER_X, y, z]), HANDOVER_X + PALM_AHEAD_M


def _smooth(u: float) -> float:
    u = min(max(u, 0.0), 1.0)
    return u * u * (3 - 2 * u)


def _slerp(Ta: np.ndarray, Tb: np.ndarray, u: float) -> np.ndarray:
    qa, qb = quat_xyzw(Ta[:3, :3]), quat_xyzw(Tb[:3, :3])
    if qa @ qb < 0:
        qb = -qb
    d = float(np.clip(qa @ qb, -1, 1))
    th = math.acos(d)
    q = qa if th < 1e-6 else (math.sin((1 - u) * th) * qa + math.sin(u * th) * qb) / math.sin(th)
    T = np.eye(4)
    T[:3, :3] = quat_matrix(q)
    T[:3, 3] = (1 - u) * Ta[:3, 3] + u * Tb[:3, 3]
    return T


@dataclass
class Episode:
    """The frames of one scripted episode, as scenes (rendering happens separately)."""

    name: str
    seed: int
    side: str
    scenes: list[Scene]
    times: list[float]


def build(name: str, seed: int, side: str = "right", mode: str = NFOV_UNBINNED.name, duration: float | None = None, start: float = 0.0) -> Episode:
    """Compose every frame's scene of scenario ``name`` (deterministic from ``seed``), from
    ``start`` s for ``duration`` s (default: to the end of the script)."""
    if side not in ("left", "right"):
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    if start < 0 or (duration is not None and duration <= 0):
        raise ValueError(f"start {start} must be >= 0 and duration {duration} > 0")
    segments = scenario(name)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xE915, list(SCENARIOS).index(name)]))
    subj = subject(seed, EPISODE_SUBJECT_BASE + int(rng.integers(0, 1000)))
    hand = HandModel(subj)
    dm = depth_mode(mode)
    poses = {seg.label: None for seg in segments}
    for label in poses:
        poses[label] = sample_pose(label, hand, side, rng)
    T_cam = look_at(CAMERA_POSITION, CAMERA_TARGET)
    total = sum(s.duration for s in segments) - start if duration is None else duration
    phase = rng.uniform(0, 2 * math.pi, 3)
    palm0, x0 = handover_point(subj, side)
    scenes, times = [], []
    first = int(round(start * FPS))
    for k in range(first, first + int(round(total * FPS))):
        t = k / FPS
        acc, seg = 0.0, segments[-1]
        for s in segments:
            if t < acc + s.duration:
                seg = s
                break
            acc += s.duration
        u = _smooth((t - acc) / seg.duration) if seg.duration > 0 else 1.0
        dx, dy = seg.person if seg.person_end is None else tuple(np.add(seg.person, u * np.subtract(seg.person_end, seg.person)))
        person = Person(x0 + dx, dy)
        pose = poses[seg.label]

        def wrist(palm):
            if palm is None:
                return rest_wrist(subj, person, side)
            return place_hand(pose, hand, person, palm0 + np.asarray(palm, dtype=float)).T_base_wrist

        Ta, Tb = wrist(seg.start), wrist(seg.end)
        T = _slerp(Ta, Tb, u)
        if seg.start is not None and seg.end is not None:
            T[:3, 3] += SWAY_M * np.sin(2 * math.pi * np.array([0.31, 0.23, 0.17]) * t + phase)
        scenes.append(compose(subj, hand, person, {side: HandState(pose, T)}, T_cam, dm))
        times.append(t)
    return Episode(name, seed, side, scenes, times)


def _render(args) -> np.ndarray:
    scene, seed, k = args
    return scene.render(np.random.default_rng(np.random.SeedSequence([seed, 0xF7A3E, k])), None)


def camera_info(scene: Scene, stamp_ns: int, cell: str = "cell0") -> CameraInfo:
    i = scene.intrinsics
    return CameraInfo(
        stamp_ns=stamp_ns, cell=cell, width=i.width, height=i.height, fx=i.fx, fy=i.fy, cx=i.cx, cy=i.cy,
        depth_mode=scene.mode.name, base_from_camera=matrix_pose(scene.T_base_camera),
    )


def truth(scene: Scene, stamp_ns: int, subject_name: str, cell: str = "cell0") -> Truth:
    return Truth(stamp_ns=stamp_ns, cell=cell, subject=subject_name, hands=[TruthHand(**h) for h in scene.truth()])


def record(
    name: str, out: Path, seed: int = 0, side: str = "right", duration: float | None = None, workers: int = 2,
    progress: Callable[[int, int], None] | None = None, start: float = 0.0, start_ns: int = 1_700_000_000_000_000_000,
) -> dict:
    """Write scenario ``name`` (from ``start`` s, for ``duration`` s) as an MCAP feed at ``out``."""
    from handover.shared.feed import FeedWriter

    ep = build(name, seed, side, duration=duration, start=start)
    tracker_rng = np.random.default_rng(np.random.SeedSequence([seed, 0x7EAC]))
    tracker = BodyTracker(tracker_rng)
    tracked = [track_scene(s, tracker) for s in ep.scenes]
    jobs = [(s, seed, k) for k, s in enumerate(ep.scenes)]
    subject_name = f"sim-{seed}-{ep.scenes[0].subject.index}"
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    ctx = mp.get_context("fork")
    meta = {"scenario": name, "seed": str(seed), "side": side, "start_s": str(start), "generator": f"handover world record {generator_version()}"}
    with FeedWriter(out, metadata=meta) as writer, ctx.Pool(workers) as pool:
        for k, depth in enumerate(pool.imap(_render, jobs, chunksize=2)):
            stamp = start_ns + int(round((ep.times[k] - ep.times[0]) * 1e9))
            scene = ep.scenes[k]
            writer.write(camera_info(scene, stamp), stamp)
            writer.write(DepthFrame(stamp_ns=stamp, seq=k, depth=depth), stamp)
            writer.write(body_frame(tracked[k], stamp), stamp)
            writer.write(truth(scene, stamp, subject_name), stamp)
            if progress:
                progress(k + 1, len(jobs))
    return {"scenario": name, "file": str(out), "frames": len(jobs), "seconds": len(jobs) / FPS, "bytes": out.stat().st_size, "seed": seed}


def generator_version() -> str:
    """A hash of the code that makes feeds: a cached feed made by other code is made again."""
    import hashlib

    from handover.shared import body, feed, geometry

    def sources(module) -> list[Path]:
        path = Path(module.__file__).resolve()
        return sorted(path.parent.rglob("*.py")) if hasattr(module, "__path__") else [path]

    h = hashlib.sha256()
    for p in sorted(Path(__file__).resolve().parent.glob("*.py")) + sources(feed) + sources(body) + sources(geometry):
        h.update(p.read_bytes())
    return h.hexdigest()[:12]


def cache_dir() -> Path:
    """Where generated feeds go: ``HANDOVER_CACHE_DIR``, else ``$XDG_CACHE_HOME/handover``
    (``Settings.cache_root``)."""
    from handover.shared.settings import Settings

    return Settings().cache_root()


def cached_feed(name: str, seed: int = 0, side: str = "right", duration: float | None = None, start: float = 0.0, progress=None) -> Path:
    """The feed of a scenario, recorded on first use into the cache (same code, same bytes)."""
    scenario(name)  # refuse unknown names before touching the cache
    tag = f"{name}-s{seed}-{side}-t{start:g}" + (f"-d{duration:g}" if duration is not None else "")
    path = cache_dir() / "feeds" / f"{tag}-{generator_version()}.mcap"
    if not path.exists():
        tmp = path.with_suffix(".recording.mcap")
        record(name, tmp, seed, side, duration, progress=progress, start=start)
        tmp.replace(path)
    return path
