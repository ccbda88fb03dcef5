"""Training data from recordings (issue 19): ``handover world dataset --from-feeds``.

Two short labelled recordings from the project's own recorder (two subjects, one grasp each,
as in the paper's protocol) are cut into crops, through the core function and through the
CLI; the crops must be the ones the run-time classifier cuts, in the synthetic dataset's format
(so ``classifier train`` and ``classifier eval`` take them unchanged); bad files are refused by
name before anything is written; and a tiny model trains from them (torch: the `train` extra).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from handover.cli import app
from handover.shared.feed import BODY_TOPIC, FeedError, FeedWriter, open_feed
from handover.shared.messages import BodyFrame, Truth
from handover.shared.taxonomy import GRASP_CLASSES
from handover.world import dataset as synthetic
from handover.world.episodes import record
from handover.services.classifier.training.feed_dataset import FeedDatasetError, FeedSource, dataset_from_feeds, parse_sources

FRAMES = 9  # 0.3 s at 30 fps


@pytest.fixture(scope="module")
def feeds(tmp_path_factory) -> dict[str, Path]:
    """Two subjects (seeds 1 and 2), each holding one grasp over the table, with truth."""
    root = tmp_path_factory.mktemp("feeds")
    a, b = root / "alice-pinch-side.mcap", root / "bob-lifting.mcap"
    assert record("present-pinch-side", a, seed=1, start=2.0, duration=FRAMES / 30, workers=1)["frames"] == FRAMES
    assert record("present-lifting", b, seed=2, start=2.0, duration=FRAMES / 30, workers=1)["frames"] == FRAMES
    return {"a": a, "b": b, "root": root}


def _rewrite(src: Path, dst: Path, *, truth: bool = True, metadata: dict | None = None, no_body_every: int = 0) -> Path:
    """A copy of a feed through the project's own reader and writer: without its truth, with
    other metadata (no ``side``), or with every n-th body frame empty (nobody tracked)."""
    k = 0
    with open_feed(src) as r, FeedWriter(dst, metadata=metadata or {}) as w:
        for item in r.items():
            msg = item.message
            if isinstance(msg, Truth) and not truth:
                continue
            if isinstance(msg, BodyFrame):
                if no_body_every and k % no_body_every == 0:
                    msg = msg.model_copy(update={"bodies": []})
                k += 1
            w.write(msg, item.log_time_ns)
    return dst


def _without_topic(src: Path, dst: Path, topic: str) -> Path:
    """A copy of a feed's MCAP records without one topic (the project's writer refuses to write
    such a file, so this goes under it, through the mcap library)."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as f, open(dst, "wb") as g:
        r = make_reader(f)
        w = Writer(g)
        w.start(profile=r.get_header().profile, library="test")
        ids: dict[int, int] = {}
        for schema, channel, message in r.iter_messages():
            if channel.topic == topic:
                continue
            if channel.id not in ids:
                sid = w.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.id] = w.register_channel(channel.topic, channel.message_encoding, sid, dict(channel.metadata))
            w.add_message(ids[channel.id], message.log_time, message.data, message.publish_time, message.sequence)
        w.finish()
    return dst


def _cli(*args: str, **env: str):
    return CliRunner().invoke(app, ["world", "dataset", *args], env=env)


def test_crops_from_the_truth_are_the_classifiers_own_in_the_datasets_format(feeds, tmp_path):
    from handover.services.classifier.core import Classifier
    from handover.services.classifier.model import DEFAULT_MODEL, GraspModel

    out = tmp_path / "data"
    s = dataset_from_feeds([FeedSource(feeds["a"]), FeedSource(feeds["b"])], out)
    manifest, arrays = synthetic.load_dataset(out)  # the synthetic dataset's own loader, sha256 checks included
    assert s["samples"] == len(arrays["label"]) == manifest["samples_total"] > 0
    assert s["samples"] + s["skipped"] == 2 * FRAMES  # one held hand per frame: cut or counted
    per_file = {Path(f["file"]).name: f for f in s["feeds"]}
    assert per_file["alice-pinch-side.mcap"]["counts"] == {"pinch-side": per_file["alice-pinch-side.mcap"]["crops"]}
    assert per_file["bob-lifting.mcap"]["counts"] == {"lifting": per_file["bob-lifting.mcap"]["crops"]}
    # labels and subjects per crop, from each file's truth; subjects numbered as they first appear
    names = [GRASP_CLASSES[i] for i in arrays["label"]]
    assert set(names) == {"pinch-side", "lifting"}
    assert np.array_equal(arrays["subject"], np.where(np.array(names) == "pinch-side", 0, 1))
    assert [x["name"] for x in manifest["subjects"]] == s["subjects"] and s["subjects"][0].startswith("sim-1-")
    assert arrays["holding"].all() and (arrays["side"] == 1).all()  # the right hand holds
    assert [r[4] for r in manifest["rows"]] == names and manifest["columns"] == list(synthetic.COLUMNS)
    assert np.all((arrays["tracker_error"] >= 0) & (arrays["tracker_error"] < 0.1))  # truth-labelled: measured
    dataset_from_feeds([FeedSource(feeds["a"]), FeedSource(feeds["b"])], tmp_path / "again")
    again = json.loads((tmp_path / "again" / "manifest.json").read_text())
    assert [sh["sha256"] for sh in again["shards"]] == [sh["sha256"] for sh in manifest["shards"]]  # draws from each frame's stamp
    # exactly the synthetic format: the same arrays, dtypes and manifest keys
    synth = tmp_path / "synthetic"
    synthetic.make_dataset(synth, subjects=[0], per_class=1, workers=1, progress=False, views_per_take=1)
    ref_manifest, ref = synthetic.load_dataset(synth)
    assert {k: (v.dtype, v.shape[1:]) for k, v in arrays.items()} == {k: (v.dtype, v.shape[1:]) for k, v in ref.items()}
    assert {"format", "version", "classes", "n_points", "crop_radius", "depth_mode", "seed", "subjects", "samples_total",
            "counts", "shards", "columns", "rows"} <= manifest.keys() & ref_manifest.keys()
    assert (manifest["format"], manifest["version"]) == (ref_manifest["format"], ref_manifest["version"])
    # the run-time crop: the service's core, on the same frames, cuts as many points around the same hand
    core = Classifier(GraspModel.load(DEFAULT_MODEL))
    rows = iter(i for i in range(len(names)) if names[i] == "pinch-side")
    with open_feed(feeds["a"]) as r:
        for f in r.frames():
            est = next(e for e in core.classify(f.depth, f.body, f.info) if e.side == "right")
            if est.status != "ok":
                continue
            i = next(rows)
            assert arrays["n_valid"][i] == est.n_points
            assert np.allclose(arrays["hand"][i], f.body.bodies[0].positions[15])  # HAND_RIGHT, the crop's centre
    assert next(rows, None) is None


def test_the_cli_labels_each_file_and_classifier_eval_takes_the_result(feeds, tmp_path):
    out = tmp_path / "given"
    r = _cli("--from-feeds", f"{feeds['a']}=pinch-top", "--from-feeds", str(feeds["b"]), "--label", "waiting", "--out", str(out))
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout.strip().splitlines()[-1])
    a, b = s["feeds"]
    assert a["labels"] == b["labels"] == "given"
    assert a["counts"] == {"pinch-top": a["crops"]} and b["counts"] == {"waiting": b["crops"]}  # the file's label wins over the truth
    assert a["given_label_disagrees_with_truth"] == a["crops"] > 0  # ... and the disagreement is counted
    assert f"{feeds['a']}: {a['crops']} crops" in r.stderr and f"{s['skipped']} hands skipped" in r.stderr
    manifest, arrays = synthetic.load_dataset(out)
    assert sorted(set(GRASP_CLASSES[i] for i in arrays["label"])) == ["pinch-top", "waiting"]
    # classifier eval reads the cut dataset unchanged (the shipped model, no torch)
    ev = CliRunner().invoke(app, ["classifier", "eval", "--data", str(out), "--json"])
    assert ev.exit_code == 0, ev.output
    assert json.loads(ev.stdout)["n"] == s["samples"]


def test_skipped_frames_are_counted_and_a_recording_without_truth_needs_a_label_and_a_hand(feeds, tmp_path):
    plain = _rewrite(feeds["a"], tmp_path / "plain.mcap", truth=False, metadata={"side": "right"}, no_body_every=3)
    bare = _rewrite(feeds["a"], tmp_path / "bare.mcap", truth=False)  # no truth, no side in the metadata
    with pytest.raises(FeedDatasetError, match=r"plain\.mcap: no label: the recording has no /handover/truth"):
        dataset_from_feeds([FeedSource(plain)], tmp_path / "x")
    s = dataset_from_feeds([FeedSource(plain, label="pinch-side")], tmp_path / "plain")
    f = s["feeds"][0]
    assert f["skipped_by_reason"].get("no_body") == 3 and f["crops"] + f["skipped"] == FRAMES  # frames 0, 3, 6 had nobody
    assert f["side"] == "right" and f["subjects"] == ["plain"]  # from the metadata; no truth, so the file's name
    _, arrays = synthetic.load_dataset(tmp_path / "plain")
    assert np.isnan(arrays["tracker_error"]).all() and (arrays["distance"] > 0.3).all()  # no truth: tracked distance
    with pytest.raises(FeedDatasetError, match=r"bare\.mcap: which hand shows the grasp\?"):
        dataset_from_feeds([FeedSource(bare, label="pinch-side")], tmp_path / "x")
    s = dataset_from_feeds([FeedSource(bare, label="pinch-side", side="right", subject="alice")], tmp_path / "bare")
    assert s["subjects"] == ["alice"] and s["samples"] == s["feeds"][0]["crops"] > 0
    # every hand skipped is an error that says why, not an empty dataset
    with pytest.raises(FeedDatasetError, match=r"no crops: every labelled hand was skipped \(low_confidence 9\)"):
        dataset_from_feeds([FeedSource(feeds["a"])], tmp_path / "none", min_confidence=3)
    assert not (tmp_path / "x").exists()


def test_bad_files_are_refused_by_name_before_anything_is_written(feeds, tmp_path):
    text = tmp_path / "notes.mcap"
    text.write_text("not a recording\n")
    truncated = tmp_path / "cut.mcap"
    truncated.write_bytes(feeds["b"].read_bytes()[:-5000])
    no_body = _without_topic(feeds["b"], tmp_path / "nobody.mcap", BODY_TOPIC)
    no_truth = _rewrite(feeds["b"], tmp_path / "unlabelled.mcap", truth=False)
    cases = [
        (text, "not an MCAP file"),
        (truncated, "truncated"),
        (no_body, "/body_tracking_data: missing"),
        (no_truth, "no label"),
        (tmp_path / "absent.mcap", "cannot open"),
    ]
    for bad, why in cases:
        out = tmp_path / f"out-{bad.stem}"
        with pytest.raises((FeedError, FeedDatasetError), match=why) as exc:
            dataset_from_feeds([FeedSource(feeds["a"]), FeedSource(bad)], out)
        assert str(bad) in str(exc.value)
        assert not out.exists()  # the good file first: still nothing written
        r = _cli("--from-feeds", str(feeds["a"]), "--from-feeds", str(bad), "--out", str(out))
        assert r.exit_code == 2 and str(bad) in r.stderr and why in r.stderr, r.output
        assert "Traceback" not in r.output and len([ln for ln in r.stderr.splitlines() if "error" in ln]) == 1
        assert not out.exists()


def test_the_options_say_what_they_mean():
    srcs = parse_sources(["a.mcap=lifting", "b.mcap"], ["waiting"], ["left"], [])
    assert [(s.path.name, s.label, s.side, s.subject) for s in srcs] == [("a.mcap", "lifting", "left", None), ("b.mcap", "waiting", "left", None)]
    assert [s.label for s in parse_sources(["a", "b"], ["lifting", "others"])] == ["lifting", "others"]
    for args, says in [
        ((["a", "b", "c"], ["lifting", "others"]), "2 --label values for 3 feeds"),
        ((["a=juggling"],), "unknown class 'juggling'"),
        ((["a"], ["juggling"]), "unknown class 'juggling'"),
        ((["a=lifting", "b"], ["others", "waiting"]), "a: labelled twice"),
        ((["a"], [], ["up"]), "side 'up'"),
    ]:
        with pytest.raises(FeedDatasetError, match=says):
            parse_sources(*args)
    for args, says in [
        (["--from-feeds", "a.mcap", "--per-class", "3"], "--per-class is for the simulated world"),
        (["--label", "lifting"], "--label applies to --from-feeds only"),
    ]:
        r = _cli(*args, "--out", "x", COLUMNS="300")
        flat = " ".join(r.output.replace("│", " ").split())  # a usage error comes in a Rich panel
        assert r.exit_code == 2 and says in flat, r.output


def test_a_tiny_model_trains_from_two_recordings(feeds, tmp_path):
    pytest.importorskip("torch")  # the `train` extra
    data, run = tmp_path / "data", tmp_path / "run"
    r = _cli("--from-feeds", str(feeds["a"]), "--from-feeds", str(feeds["b"]), "--out", str(data))
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(app, ["classifier", "train", "--data", str(data), "--out", str(run), "--epochs", "1",
                                 "--batch-size", "4", "--threads", "1"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["val_subjects"] == [1] and summary["train"] > 0 and summary["val"] > 0  # the second recording's subject held out
    history = json.loads((run / "history.json").read_text())
    assert len(history["history"]) == 1 and np.isfinite(history["history"][0]["train_loss"])
    import torch

    state = torch.load(run / "best.pt", weights_only=False)
    assert state["manifest_parameters"]["format"] == synthetic.FORMAT and state["manifest_parameters"]["subjects"] == [0, 1]
    assert (run / "last.pt").stat().st_size > 10_000


def test_training_on_one_recorded_subject_is_refused_in_one_line(feeds, tmp_path):
    pytest.importorskip("torch")
    data = tmp_path / "data"
    assert _cli("--from-feeds", str(feeds["a"]), "--out", str(data)).exit_code == 0
    r = CliRunner().invoke(app, ["classifier", "train", "--data", str(data), "--out", str(tmp_path / "run"), "--epochs", "1"])
    assert r.exit_code == 2 and "need at least 2 subjects" in r.output and "Traceback" not in r.output


def test_a_driver_recording_cuts_through_its_lens_as_the_classifier_does(feeds, tmp_path):
    """A recording of the Azure Kinect ROS driver (a rosbag2 folder, ``rational_polynomial``
    lens, no truth, no project metadata): one label and one hand for the file, and the crops
    back-projected through the lens, as the service's core cuts them."""
    from handover.services.classifier.core import Classifier
    from handover.services.classifier.model import DEFAULT_MODEL, GraspModel
    from tests.test_feed_kinect import write_driver_bag

    bag = write_driver_bag(feeds["a"], tmp_path / "kinect")
    with pytest.raises(FeedDatasetError, match="which hand shows the grasp"):
        dataset_from_feeds([FeedSource(bag, label="pinch-side")], tmp_path / "x")
    s = dataset_from_feeds([FeedSource(bag, label="pinch-side", side="right")], tmp_path / "data")
    _, arrays = synthetic.load_dataset(tmp_path / "data")
    assert s["subjects"] == ["kinect"] and len(arrays["label"]) == s["samples"] > 0
    core = Classifier(GraspModel.load(DEFAULT_MODEL))
    with open_feed(bag) as r:
        want = [e.n_points for f in r.frames() for e in core.classify(f.depth, f.body, f.info) if e.side == "right" and e.status == "ok"]
    assert arrays["n_valid"].tolist() == want
