"""The `handover` CLI: every command explains itself; the bus bench runs on the real path."""

import json
import os
import subprocess
import sys

import pytest
from typer.main import get_command

from handover.cli import app
from tests.conftest import free_port


def _commands(group, prefix=()):
    for name, cmd in group.commands.items():
        yield prefix + (name,), cmd
        if hasattr(cmd, "commands"):
            yield from _commands(cmd, prefix + (name,))


def handover(*args, timeout=60, env=None):
    return subprocess.run([sys.executable, "-m", "handover.cli", *args], capture_output=True, text=True, timeout=timeout,
                          env=None if env is None else {**os.environ, **env})


@pytest.mark.parametrize("path", [p for p, _ in _commands(get_command(app))], ids=lambda p: " ".join(p))
def test_every_command_has_help(path):
    cmd = get_command(app)
    for part in path:
        cmd = cmd.commands[part]
    assert cmd.help and len(cmd.help.split()) >= 5, f"`handover {' '.join(path)}` needs a real help text"
    out = handover(*path, "--help")
    assert out.returncode == 0 and "Usage" in out.stdout


def test_status_with_nothing_up_says_so_and_fails(tmp_path):
    port = free_port()
    out = handover("status", "--connect", f"tcp/127.0.0.1:{port}", "--wait", "0.3", "--json", "--cell", "nobody",
                   env={"HANDOVER_CACHE_DIR": str(tmp_path)})
    assert out.returncode == 1
    got = json.loads(out.stdout)
    assert got["services"] == [] and f"tls/127.0.0.1:{port}" in got["error"]  # no router there to join (tcp/ is taken as tls/)
    assert "no bus to join" in out.stderr and "Traceback" not in out.stderr


def test_bus_bench_json_runs_the_real_path():
    out = handover("bus", "bench", "--json", "--latency-n", "30", "--throughput-n", "40", timeout=120)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    for name in ("depth", "small"):
        e = result[name]
        assert e["latency_received"] == 30 and e["throughput_received"] == 40  # nothing lost
        assert 0 < e["p50_ms"] <= e["p99_ms"]
    assert result["depth"]["payload_bytes"] > 640 * 576 * 2
    assert result["decode_errors"] == {}


def test_version_prints_the_package_version():
    from importlib.metadata import version

    from typer.testing import CliRunner

    r = CliRunner().invoke(app, ["--version"])
    assert r.exit_code == 0, r.output
    assert r.output == f"handover {version('handover')}\n"


@pytest.mark.parametrize("path", [(), ("bench",), ("world", "scenarios")], ids=lambda p: " ".join(p) or "handover")
def test_dash_h_is_help(path):
    from typer.testing import CliRunner

    runner = CliRunner()
    short, long = runner.invoke(app, [*path, "-h"]), runner.invoke(app, [*path, "--help"])
    assert short.exit_code == 0, short.output
    assert "Usage" in short.output and short.output == long.output


def _options(group, prefix=()):
    for path, cmd in _commands(group, prefix):
        for p in getattr(cmd, "params", ()):
            yield path, p


def test_flags_read_as_flags():
    """A flag's help shows no value placeholder (`--json <bool>` invited `--json true`), a flag
    takes no value, and every option that takes one still shows its type."""
    from typer.testing import CliRunner

    root = get_command(app)
    flags = sorted({path for path, p in _options(root) if getattr(p, "is_flag", False)})
    assert ("status",) in flags and ("run",) in flags
    runner = CliRunner()
    for path in flags:
        out = runner.invoke(app, [*path, "--help"], env={"COLUMNS": "200"})
        assert out.exit_code == 0 and "<bool>" not in out.output, (path, out.output)
    status_help = runner.invoke(app, ["status", "--help"], env={"COLUMNS": "200"}).output
    assert "--wait" in status_help and "<float>" in status_help
    line = next(ln for ln in status_help.splitlines() if "--json" in ln)
    assert line.split("--json", 1)[1].split()[0] == "Print"  # the help text follows the flag directly


def test_json_is_a_flag(empty_router):
    from typer.testing import CliRunner

    endpoint, cache = empty_router
    args = ["status", "--connect", endpoint, "--wait", "0.2", "--cell", "nobody"]
    r = CliRunner().invoke(app, [*args, "--json"], env={"HANDOVER_CACHE_DIR": cache})
    assert r.exit_code == 1  # nobody alive; the result is still JSON on stdout
    assert json.loads(r.stdout)["services"]
    assert "no service is alive" in r.stderr
    r = CliRunner().invoke(app, [*args, "--json", "true"], env={"HANDOVER_CACHE_DIR": cache})
    assert r.exit_code == 2 and "true" in r.stderr  # a flag takes no value: a usage error that names it


@pytest.mark.parametrize("args, says", [
    (["--closed-loop", "--feed", "x.mcap"], "--feed replays a recording; --closed-loop plays the simulated persons instead"),
    (["--closed-loop", "--scenario", "present-on-open-palm", "--loop"], "--scenario, --loop replay a recording"),
    (["--closed-loop", "--trials", "0"], "0: expected 1 to 100 persons"),
    (["--trials", "3"], "--trials counts the closed loop's persons: give --closed-loop with it"),
], ids=["feed", "scenario-loop", "no-persons", "trials-alone"])
def test_the_demos_modes_refuse_each_others_options_before_starting_anything(args, says):
    from typer.testing import CliRunner

    r = CliRunner().invoke(app, ["demo", *args], env={"COLUMNS": "300"})
    flat = " ".join(r.output.replace("│", " ").split())
    assert r.exit_code == 2 and says in flat, r.output
