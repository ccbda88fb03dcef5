"""The CLI with its output going to a pipe, as in ``handover status | less`` or a CI log.

A table keeps every cell whole however wide it is (Rich used to render at 80 columns when no
terminal was attached, cutting ``planner`` to ``plann…``), and ``handover run`` keeps stdout for
its result: a bad argument or a refused feed is said on stderr, with a non-zero exit.

Each command runs as a real process with stdin, stdout and stderr all pipes and no COLUMNS in
its environment, so no terminal anywhere lends it a width.
"""

from __future__ import annotations

import os
import subprocess
import sys

from handover.shared.topics import SERVICES

ELLIPSIS = "\u2026"


def handover(*args: str, timeout: float = 60, cache: str | None = None) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "LINES", "FORCE_COLOR", "TTY_COMPATIBLE")}
    if cache is not None:
        env["HANDOVER_CACHE_DIR"] = cache
    return subprocess.run([sys.executable, "-m", "handover.cli", *args], stdin=subprocess.DEVNULL, capture_output=True,
                          text=True, timeout=timeout, env=env)


def test_a_piped_table_keeps_every_cell_whole(empty_router):
    endpoint, cache = empty_router
    out = handover("status", "--connect", endpoint, "--wait", "0.2", "--cell", "nobody", cache=cache)
    assert out.returncode == 1
    assert ELLIPSIS not in out.stdout, out.stdout
    header = next(ln for ln in out.stdout.splitlines() if "service" in ln and "alive" in ln)
    for column in ("service", "uptime s", "bad msgs", "last error"):  # one header line, each title whole
        assert column in header, header
    rows = {ln.split()[1]: ln for ln in out.stdout.splitlines() if ln.split()[1:2] and ln.split()[1] in SERVICES}
    assert set(rows) == set(SERVICES), out.stdout
    assert "\x1b[" not in out.stdout  # no colour codes in a pipe
    assert "no service is alive" in out.stderr and "no service" not in out.stdout


def test_a_piped_run_table_is_not_cut(monkeypatch):
    """The trial table of `handover run` (ten columns and a long trial id: wider than 80), piped:
    every label and value whole. The run itself is replaced by a record, so only the table's
    rendering is under test here (tests/test_run.py runs the real thing)."""
    import handover.run
    from typer.testing import CliRunner

    from handover.cli import app

    record = {"trial_id": "trial-run-2024-01-01-0001", "outcome": "success", "planning_success_rate": 0.75,
              "grasp_success_rate": 1.0, "action_execution_s": 4.25, "total_execution_s": 6.5, "trial_duration_s": 7.0,
              "replans": 2, "backoffs": 1, "hand_contacts": 0}
    monkeypatch.setattr(handover.run, "run_feed", lambda *a, **k: [record])
    monkeypatch.delenv("COLUMNS", raising=False)
    feed = os.path.join(os.path.dirname(__file__), "..", "data", "hold-pinch-side.mcap")
    r = CliRunner().invoke(app, ["run", "--feed", feed])
    assert r.exit_code == 0, r.output
    assert ELLIPSIS not in r.stdout, r.stdout
    row = next(ln for ln in r.stdout.splitlines() if record["trial_id"] in ln)
    for cell in ("success", "0.75", "1.00", "4.25", "6.50", "7.00"):
        assert cell in row, row
    header = next(ln for ln in r.stdout.splitlines() if "outcome" in ln)
    for label in ("plan ok", "grasp ok", "action s", "total s", "trial s", "back-offs", "contacts"):
        assert label in header, header


def test_run_says_its_errors_on_stderr(tmp_path):
    bad = tmp_path / "not-a-feed.mcap"
    bad.write_text("garbage")
    for args, words in (
        (("--feed", str(bad)), ("not an MCAP file",)),  # the feed is refused before anything starts
        (("--feed", str(bad), "--json"), ("not an MCAP file",)),
        (("--feed", str(tmp_path / "missing.mcap")), ("no such file",)),
        (("--feed", str(bad), "--method", "magic"), ("magic", "ours")),
    ):
        out = handover("run", *args)
        assert out.returncode != 0, (args, out.stdout, out.stderr)
        assert out.stdout == "", (args, out.stdout)
        flat = " ".join(out.stderr.replace("\u2502", " ").split())
        assert all(w in flat for w in words), (args, out.stderr)


def _env_handover(*args: str, **env: str) -> subprocess.CompletedProcess:
    full = {k: v for k, v in os.environ.items() if not k.startswith("HANDOVER_")} | env
    return subprocess.run([sys.executable, "-m", "handover.cli", *args], stdin=subprocess.DEVNULL, capture_output=True,
                          text=True, timeout=60, env=full)


def test_bad_files_and_settings_end_in_one_line_and_status_2_not_a_traceback(tmp_path):
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"not a recording")
    cases = [
        (("classifier", "eval", "--feed", str(garbage)), {}, f"{garbage}: not an MCAP file"),
        (("classifier", "eval", "--feed", str(garbage), "--model", str(garbage)), {}, "garbage.json: model card missing or not JSON"),
        (("status",), {"HANDOVER_HEARTBEAT_S": "inf"}, "bad setting heartbeat_s: Input should be a finite number (got 'inf')"),
        (("status",), {"HANDOVER_BUS__CONNECT": "not json"}, 'error parsing value for field "bus"'),
    ]
    for args, env, said in cases:
        out = _env_handover(*args, **env)
        assert out.returncode == 2, (args, env, out.stderr)
        assert "Traceback" not in out.stderr and said in out.stderr, (args, env, out.stderr)
        assert out.stdout == "", out.stdout
    # a mistyped variable is named, with the setting it was likely meant for, and the command runs
    out = _env_handover("--version", HANDOVER_HEARTBEATS="1")
    assert out.returncode == 0 and "HANDOVER_HEARTBEATS is no setting" in out.stderr and "HANDOVER_HEARTBEAT_S" in out.stderr
