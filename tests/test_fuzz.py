"""`handover fuzz`: the payload generator alone, then short real runs against the six services.

The generator must make every kind it names and nothing the codec accepts, and the codec must
refuse all of it with a DecodeError (never another exception, never its catch-all). The real
runs start the services over Zenoh on free loopback ports, as `handover fuzz` does: one reports
no crash and no uncounted failure, one is told of a subscription that does not exist and must
report what it then finds uncounted.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections import Counter

import psutil
import pytest
from handover.shared import messages as m
from handover.shared import topics
from handover.shared.codec import REASONS, DecodeError, decode, encode

from handover import fuzz

TYPES = sorted({t.type for t in topics.TOPICS} | {m.PlanResult}, key=lambda c: c.__name__)


@pytest.mark.parametrize("cls", TYPES, ids=lambda c: c.__name__)
def test_every_kind_is_made_and_every_payload_is_refused_by_the_codec(cls):
    payloads = fuzz.PayloadGenerator(cls, seed=3).take(40 * len(fuzz.KINDS))
    assert Counter(p.kind for p in payloads) == {k: 40 for k in fuzz.KINDS}
    for p in payloads:
        with pytest.raises(DecodeError) as info:  # any other exception fails the test as it is
            decode(p.data, cls)
        assert info.value.code == p.code and p.code in REASONS
        assert p.code != "internal", f"{p.kind} reached the codec's catch-all: {info.value}"


def test_each_kind_reaches_the_checks_it_is_named_for():
    by_kind: dict[str, set[str]] = {}
    for cls in (m.DepthFrame, m.BodyFrame, m.RobotCommand, m.Control, m.GraspEstimate):
        for p in fuzz.PayloadGenerator(cls, seed=1).take(100 * len(fuzz.KINDS)):
            by_kind.setdefault(p.kind, set()).add(p.code)
    assert {"magic", "version", "header_json", "header_shape", "header_size"} <= by_kind["header_corrupt"]
    assert "header_depth" in by_kind["deep_nesting"]
    assert {"header_size", "array_spec", "array_size", "array_bounds", "too_many_arrays"} <= by_kind["huge_size"]
    assert {"short", "header_size"} <= by_kind["truncate"]
    assert {"too_long", "invalid"} <= by_kind["oversize_array"]
    assert "invalid" in by_kind["non_finite"] and "invalid" in by_kind["wrong_field_type"]
    assert "wrong_type" in by_kind["wrong_type"] and "magic" in by_kind["random_bytes"]


def test_the_payloads_follow_the_seed():
    a = [p.data for p in fuzz.PayloadGenerator(m.RobotCommand, seed=5).take(50)]
    b = [p.data for p in fuzz.PayloadGenerator(m.RobotCommand, seed=5).take(50)]
    c = [p.data for p in fuzz.PayloadGenerator(m.RobotCommand, seed=6).take(50)]
    assert a == b and a != c


def test_a_valid_example_is_never_sent_and_a_numpy_dtype_syntax_error_is_an_array_spec_refusal():
    for cls, msg in fuzz.examples().items():
        assert fuzz.refusal(encode(msg), cls) is None  # the examples the kinds mutate are valid
    # found by the fuzzer: numpy parses a dtype like ",f4" with ast and raises SyntaxError, which
    # reached the codec's catch-all (code internal) instead of the array-spec check
    good = encode(fuzz.examples()[m.DepthFrame])
    bad = good.replace(b'["<u2"', b'[",f4"', 1)
    assert bad != good
    with pytest.raises(DecodeError) as info:
        decode(bad, m.DepthFrame)
    assert info.value.code == "array_spec"


def test_fuzz_cli_refuses_a_bad_option_before_starting_anything():
    out = subprocess.run([sys.executable, "-m", "handover.cli", "fuzz", "--settle", "0"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "--settle" in out.stderr


def _gone(pid: int | None) -> bool:
    return pid is None or not psutil.pid_exists(pid) or psutil.Process(pid).status() == psutil.STATUS_ZOMBIE


def test_a_short_real_run_finds_no_crash_and_no_uncounted_failure(tmp_path):
    env = dict(os.environ, HANDOVER_CACHE_DIR=str(tmp_path))  # nothing of the run lands in ~/.cache
    out = subprocess.run([sys.executable, "-m", "handover.cli", "fuzz", "--per-topic", "300", "--flood", "100", "--heartbeat", "0.3",
                          "--settle", "30", "--seed", "7", "--json"], capture_output=True, text=True, timeout=150, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    report = json.loads(out.stdout)  # the whole of stdout: the services' own output went elsewhere
    totals = report["totals"]
    assert totals["sent"] == 400 * len(fuzz.targets("cell0"))
    assert totals["crashes"] == 0 and totals["uncounted"] == 0 and totals["overcounted"] == 0 and totals["internal"] == 0
    assert report["ok"] and report["log"] is None
    for row in report["topics"]:
        assert row["sent"] == 400 and set(row["kinds"]) == set(fuzz.KINDS)
        for name, seen in row["listeners"].items():
            assert seen["counted"] == seen["expected"] == 400 * seen["subscriptions"], (row["topic"], name)
    asked = sum(t.query for t in fuzz.targets("cell0"))  # the planner's plans and the tasker's backlog
    assert asked == 2
    assert report["queries"] == {"sent": 400 * asked, "refused": 400 * asked}  # every malformed request got an error reply
    for s in report["services"]:
        assert s["alive"] and s["exit_codes"] == []
        assert s["rss_before_mib"] > 0 and s["rss_after_mib"] > 0
        assert 0 < s["heartbeat_gap_s"] < 10 and 0 < s["heard_gap_s"] < 10
        assert _gone(s["pid"]), f"{s['service']} (pid {s['pid']}) outlived the run"


def test_a_failure_the_services_did_not_count_is_reported(monkeypatch, tmp_path):
    # claim the panel listens on robot/command: every payload sent there is then one it "missed"
    listeners = {**fuzz.LISTENERS, "robot/command": {"robot_sim": 1, "panel": 1}}
    monkeypatch.setattr(fuzz, "LISTENERS", listeners)
    from handover.shared.settings import Settings

    report = fuzz.run_fuzz(fuzz.FuzzOptions(per_topic=40, flood=0, heartbeat_s=0.3, settle_s=8), Settings(cache_dir=tmp_path),
                           log_path=tmp_path / "services.log")
    panel = next(s for s in report["services"] if s["service"] == "panel")
    assert panel["uncounted"] == 40 and panel["by_kind"]["RobotCommand"] == {"expected": 40, "counted": 0}
    assert report["totals"]["uncounted"] == 40 and report["totals"]["crashes"] == 0
    assert not report["ok"] and report["log"] == str(tmp_path / "services.log")
    assert (tmp_path / "services.log").read_text()  # the services' output, kept for whoever reads the verdict
