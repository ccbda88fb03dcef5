"""compose.yaml and the Dockerfile, validated without a Docker engine.

`docker-compose config` (Debian's docker-compose, installed by .ci/run) parses and validates the
file against the Compose schema; the rest checks it against the project itself: every command
is a real entry point, every HANDOVER_ variable a real setting with a valid value.
"""

import importlib.util
import os
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
import yaml

from handover.shared.settings import Settings, setting_paths
from handover.shared.topics import ALL_SERVICES, SERVICES

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def compose() -> dict:
    exe = shutil.which("docker-compose")
    assert exe, "docker-compose is not installed (apt-get install docker-compose; .ci/run does it)"
    out = subprocess.run([exe, "-f", str(ROOT / "compose.yaml"), "config"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, f"compose.yaml is invalid:\n{out.stderr}"
    return yaml.safe_load(out.stdout)


NOT_SERVICES = ("zenohd", "bus-keys")
"""The router and the one-shot job that writes the bus's credentials and the router's ACL."""


def test_router_and_one_container_per_service(compose):
    services = compose["services"]
    assert set(services) == {*NOT_SERVICES, *ALL_SERVICES}  # franka too, in its profile
    assert services["zenohd"]["image"].startswith("eclipse/zenoh:")
    assert "tls/0.0.0.0:7447" in services["zenohd"]["command"]
    for name in SERVICES:
        svc = services[name]
        assert svc["image"] == "handover:latest" and svc["build"]["context"] == str(ROOT)
        assert svc["restart"] in ("unless-stopped", "always", "on-failure")
        assert "zenohd" in svc["depends_on"]
        assert svc["environment"]["HANDOVER_BUS__CONNECT"] == '["tls/zenohd:7447"]'


def _mounts(svc) -> dict[str, str]:
    """target -> volume name of a service's named-volume mounts (short ``name:/path[:ro]`` or long syntax)."""
    out = {}
    for v in svc.get("volumes", []):
        if isinstance(v, str):
            source, target = v.split(":")[:2]
            if not source.startswith(("/", ".")):
                out[target] = source
        elif v.get("type") == "volume":
            out[v["target"]] = v["source"]
    return out


def test_the_router_requires_credentials_and_each_service_has_only_its_own(compose):
    services = compose["services"]
    router = services["zenohd"]
    cmd = router["command"]
    assert cmd[cmd.index("-c") + 1] == "/keys/router.json5"
    assert _mounts(router) == {"/keys": "bus-router"}
    assert router["depends_on"]["bus-keys"]["condition"] == "service_completed_successfully"
    keys = services["bus-keys"]
    assert keys["command"][:3] == ["python", "-m", "handover.shared.access"]
    assert _mounts(keys) == {"/keys/router": "bus-router", **{f"/keys/{s}": f"bus-{s}" for s in ALL_SERVICES}}
    for name in ALL_SERVICES:
        svc = services[name]
        env = svc["environment"]
        assert env["HANDOVER_BUS__USER"] == name and env["HANDOVER_BUS__MODE"] == "client"
        data = {"panel": "panel-data", "tasker": "tasker-data"}  # the panel's ledger, the tasker's trial journal
        own = {"/run/handover-bus": f"bus-{name}", **({"/var/lib/handover": data[name]} if name in data else {})}
        assert _mounts(svc) == own, f"{name} must see its own password only"
        assert env["HANDOVER_BUS__PASSWORD_FILE"] == "/run/handover-bus/password"
        assert env["HANDOVER_BUS__ROOT_CA_FILE"] == "/run/handover-bus/ca.pem"  # zenohd's CA, from the same volume
        assert "HANDOVER_BUS__PASSWORD" not in env  # never a password in the compose file
        assert svc["depends_on"]["bus-keys"]["condition"] == "service_completed_successfully"
    assert set(compose["volumes"]) == {"bus-router", *(f"bus-{s}" for s in ALL_SERVICES), "panel-data", "tasker-data"}


def test_the_key_job_writes_a_router_config_that_admits_each_service(compose, tmp_path, monkeypatch):
    """Run what bus-keys runs, then start the router it configures (as a Zenoh session, on a free
    port) and join it as a service with the password file compose mounts."""
    import json

    import zenoh

    from handover.shared import access, topics
    from handover.shared.bus import Bus, BusError, free_port, wait_for
    from handover.shared.messages import Control
    from handover.shared.settings import BusSettings

    cell = compose["services"]["bus-keys"]["environment"]["HANDOVER_CELL"]
    for s in SERVICES:
        (tmp_path / s).mkdir()
    monkeypatch.setenv("HANDOVER_CELL", cell)
    assert access.main(["compose", "--out", str(tmp_path)]) == 0
    ca = (tmp_path / "router" / "ca.pem").read_text()
    assert access.main(["compose", "--out", str(tmp_path)]) == 0  # a second start keeps the passwords and the CA
    assert (tmp_path / "router" / "ca.pem").read_text() == ca
    creds = access.read_credentials(tmp_path / "router" / "credentials")
    for s in SERVICES:
        pw = tmp_path / s / "password"
        assert pw.read_text().strip() == creds[s] and pw.stat().st_mode & 0o077 == 0
        assert (tmp_path / s / "ca.pem").read_text() == ca and (tmp_path / s / "ca.pem").stat().st_mode & 0o077 == 0
    conf = json.loads((tmp_path / "router" / "router.json5").read_text())
    assert conf["transport"]["auth"]["usrpwd"]["dictionary_file"] == "/keys/credentials"
    assert conf["transport"]["link"]["tls"] == {"listen_certificate": "/keys/router.pem", "listen_private_key": "/keys/router.key"}
    assert conf["access_control"] == access.acl(cell) and conf["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]
    router = zenoh.open(zenoh.Config.from_json5(json.dumps(_local(conf, tmp_path, port := free_port()))))
    try:
        def join(user):
            return Bus(Settings(cell=cell, bus=BusSettings(mode="client", connect=[f"tls/127.0.0.1:{port}"], user=user,
                                                           password_file=tmp_path / user / "password",
                                                           root_ca_file=tmp_path / user / "ca.pem")), user)

        with join("tasker") as tasker, join("panel") as panel, join("planner") as planner:
            got = []
            tasker.subscribe(topics.CONTROL, got.append)
            import time

            time.sleep(0.5)
            planner.publish(topics.CONTROL, Control(stamp_ns=1, action="reset"))  # not the planner's to send
            panel.publish(topics.CONTROL, Control(stamp_ns=2, action="pause"))
            assert wait_for(lambda: got, 5)
            time.sleep(0.3)
            assert [c.stamp_ns for c in got] == [2]
        (tmp_path / "wrong").write_text("nope\n")
        with pytest.raises(BusError, match="as tasker"):
            Bus(Settings(cell=cell, bus=BusSettings(mode="client", connect=[f"tls/127.0.0.1:{port}"], user="tasker",
                                                    password_file=tmp_path / "wrong", root_ca_file=tmp_path / "tasker" / "ca.pem")), "tasker")
    finally:
        router.close()


def _local(conf: dict, keys: Path, port: int) -> dict:
    """zenohd's configuration as bus-keys wrote it, run here: on a loopback port, with the files
    of ``keys/router`` where zenohd has them at /keys."""
    conf["listen"]["endpoints"] = [f"tls/127.0.0.1:{port}"]
    conf["transport"]["auth"]["usrpwd"]["dictionary_file"] = str(keys / "router" / "credentials")
    conf["transport"]["link"]["tls"] = {k: v.replace("/keys/", f"{keys}/router/") for k, v in conf["transport"]["link"]["tls"].items()}
    return conf


def test_the_panel_port_is_published(compose):
    ports = compose["services"]["panel"]["ports"]
    targets = [int(str(p).split(":")[-1].split("/")[0]) if not isinstance(p, dict) else int(p["target"]) for p in ports]
    assert Settings().panel.port in targets
    assert all(str(p).startswith("127.0.0.1:") for p in ports if not isinstance(p, dict))  # not open to the LAN by default
    assert compose["services"]["panel"]["environment"]["HANDOVER_PANEL__HOST"] == "0.0.0.0"


def _scripts() -> set[str]:
    return set(tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"])


def test_every_command_is_an_entry_point(compose):
    for name, svc in compose["services"].items():
        if name == "zenohd":
            continue
        cmd = svc["command"]
        if name == "bus-keys":
            assert importlib.util.find_spec(cmd[2]) is not None and cmd[3] == "compose"
            continue
        if cmd[:2] == ["python", "-m"]:
            module = cmd[2]
            assert module == f"handover.services.{name}", f"{name} runs {module}"
            assert importlib.util.find_spec(module + ".__main__") is not None, f"{module} has no __main__"
        else:
            assert cmd[0] in _scripts(), f"{name} runs {cmd[0]}, which is no console script"


def test_every_environment_variable_is_a_real_setting(compose, monkeypatch):
    known = setting_paths()
    for name, svc in compose["services"].items():
        if name in NOT_SERVICES:
            continue
        env = svc.get("environment", {})
        handover = {k: v for k, v in env.items() if k.startswith("HANDOVER_")}
        unknown = set(handover) - known
        assert not unknown, f"{name} sets unknown settings {unknown}"
        for k in list(os.environ):
            if k.startswith("HANDOVER_"):
                monkeypatch.delenv(k)
        for k, v in handover.items():
            monkeypatch.setenv(k, v)
        monkeypatch.setattr(Path, "is_file", lambda p: str(p) in ("/run/handover-bus/password", "/run/handover-bus/ca.pem") or os.path.isfile(p))
        s = Settings()  # the values themselves validate (the mounted password file exists in the container only)
        monkeypatch.undo()
        assert s.bus.user == name
        # franka is on the host's network (libfranka's UDP): it reaches the router's published port
        router = ["tls/127.0.0.1:7447"] if name == "franka" else ["tls/zenohd:7447"]
        assert s.bus.connect == router and s.bus.multicast_scouting is False


def _instructions() -> list[str]:
    """The Dockerfile's instructions, comments dropped and continued lines joined (as Docker reads them)."""
    out, cur = [], ""
    for ln in (ROOT / "Dockerfile").read_text().splitlines():
        if ln.lstrip().startswith("#") or (not ln.strip() and not cur):
            continue
        cur += ln.rstrip().removesuffix("\\").strip() + " " if ln.rstrip().endswith("\\") else ln.strip()
        if not ln.rstrip().endswith("\\"):
            out.append(cur)
            cur = ""
    return out


def _arg_defaults() -> dict[str, str]:
    return dict(ln.split(None, 1)[1].split("=", 1) for ln in _instructions() if ln.startswith("ARG ") and "=" in ln)


def test_dockerfile_builds_the_project_image():
    lines = _instructions()
    base = next(ln for ln in lines if ln.startswith("FROM")).split()[1]
    base = _arg_defaults().get(base.strip("${}"), base)  # FROM ${PYTHON_IMAGE}: its default
    assert re.match(r"python:3\.1[1-9]", base)
    copied = {ln.split()[1] for ln in lines if ln.startswith("COPY")}
    assert {"handover", "shared", "services", "pyproject.toml"} <= copied
    assert "world" not in copied  # the simulator stays out of the service image
    for path in copied:
        assert (ROOT / path).exists(), f"Dockerfile copies {path}, which does not exist"
    install = next(ln for ln in lines if "pip install" in ln)
    assert "pip install ." in install and "[train" not in install  # the services need no torch
    cmd = next(ln for ln in lines if ln.startswith("CMD"))
    assert '"handover"' in cmd and "handover" in _scripts()
    users = [ln.split()[1] for ln in lines if ln.startswith("USER")]
    assert users and users[-1] not in ("root", "0"), "the services must not run as root"


def test_files_the_containers_are_pointed_at_are_in_the_image(compose):
    copied = {ln.split()[1] for ln in (ROOT / "Dockerfile").read_text().splitlines() if ln.startswith("COPY")}
    for name, svc in compose["services"].items():
        for key, value in (svc.get("environment") or {}).items():
            if isinstance(value, str) and value.startswith("/app/"):
                rel = value.removeprefix("/app/")
                assert rel.split("/")[0] in copied, f"{name}: {key}={value}, but the Dockerfile does not copy {rel.split('/')[0]}"
                assert (ROOT / rel).is_file(), f"{name}: {key}={value} does not exist in the repository"


def test_the_panel_page_ships_with_the_package():
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    assert "static/*" in cfg["handover.services.panel"]
    assert (ROOT / "services" / "panel" / "static" / "index.html").is_file()


# -- issue 16: build context, image pins, hardening, health checks, router port, telemetry ----


def _config(**env: str) -> dict:
    """``docker-compose config`` with these variables set (what a user's shell would set)."""
    out = subprocess.run([shutil.which("docker-compose"), "-f", str(ROOT / "compose.yaml"), "config"], check=False, capture_output=True,
                         text=True, timeout=60, env={**os.environ, **env})
    assert out.returncode == 0, out.stderr
    return yaml.safe_load(out.stdout)


def _raw_compose() -> dict:
    """compose.yaml as written (variables not substituted)."""
    return yaml.safe_load((ROOT / "compose.yaml").read_text())


def _ignored(rel: str, rules: list[tuple[bool, re.Pattern]]) -> bool:
    """Docker's .dockerignore rule: the last pattern that matches the path or one of its parent
    folders decides; ``!`` re-includes."""
    parts = rel.split("/")
    prefixes = ["/".join(parts[: i + 1]) for i in range(len(parts))]
    out = False
    for negate, rx in rules:
        if any(rx.fullmatch(p) for p in prefixes):
            out = not negate
    return out


def _dockerignore_rules() -> list[tuple[bool, re.Pattern]]:
    path = ROOT / ".dockerignore"
    assert path.is_file(), "no .dockerignore: the whole checkout, .venv included, is sent as the build context"
    rules = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        negate = line.startswith("!")
        pat = os.path.normpath(line.removeprefix("!").strip()).lstrip("/")
        rx = "".join(".*" if tok == "**" else "[^/]*" if tok == "*" else "[^/]" if tok == "?" else
                     tok if tok.startswith("[") else re.escape(tok)  # [co]: a character class, as in Go's filepath.Match
                     for tok in re.findall(r"\*\*|\*|\?|\[[^\]]*\]|[^*?\[]+", pat))
        rules.append((negate, re.compile(rx.replace(".*/", "(.*/)?"))))
    return rules


def test_the_build_context_holds_what_the_dockerfile_copies_and_little_else():
    rules = _dockerignore_rules()
    reopened = [rx.pattern for negate, rx in rules if negate]
    sent, size = [], 0
    for dirpath, dirnames, filenames in os.walk(ROOT):
        rel_dir = os.path.relpath(dirpath, ROOT)
        rel_dir = "" if rel_dir == "." else rel_dir + "/"
        # like Docker, skip an ignored folder unless an exception could re-include something in it
        dirnames[:] = [d for d in dirnames if not _ignored(rel_dir + d, rules)
                       or any(p.startswith(re.escape(rel_dir + d)) for p in reopened)]
        for f in filenames:
            rel = rel_dir + f
            if not _ignored(rel, rules):
                sent.append(rel)
                size += os.path.getsize(ROOT / rel)
    assert size < 64 * 2**20, f"the build context is {size / 2**20:.0f} MiB"
    for heavy in (".venv/", ".git/", "runs/", "world/", "tests/", ".hypothesis/", "handover.egg-info/"):
        assert not [s for s in sent if s.startswith(heavy)], f"{heavy} is sent to the build"
    assert not [s for s in sent if "__pycache__" in s]
    sources = {src for ln in _instructions() if ln.startswith("COPY") for src in ln.split()[1:-1]}
    for src in sources:
        files = [str(p.relative_to(ROOT)) for p in (ROOT / src).rglob("*") if p.is_file() and "__pycache__" not in p.parts] \
            if (ROOT / src).is_dir() else [src]
        missing = set(files) - set(sent)
        assert files and not missing, f"the Dockerfile copies {src}, but .dockerignore leaves out {sorted(missing)[:5]}"


DIGEST = re.compile(r"@sha256:[0-9a-f]{64}$")


def test_every_base_image_is_pinned_by_digest_or_through_a_variable_that_takes_one():
    """A tag moves. Each image is either ``name@sha256:...`` or a variable a digest can be given
    in; the defaults are tags because no registry could be asked for digests when this was written."""
    args = _arg_defaults()
    header = _instructions()[: next(i for i, ln in enumerate(_instructions()) if ln.startswith("FROM"))]
    for ln in (ln for ln in _instructions() if ln.startswith("FROM")):
        image = ln.split()[1]
        var = re.fullmatch(r"\$\{?(\w+)\}?", image)
        assert DIGEST.search(image) or (var and any(h.startswith(f"ARG {var[1]}") for h in header)), \
            f"Dockerfile: {ln} is neither pinned by digest nor an ARG declared before FROM"
    raw = _raw_compose()
    for name, svc in raw["services"].items():
        if "build" in svc:  # built here, from the Dockerfile's FROM; the build passes its base on
            assert svc["build"]["args"]["PYTHON_IMAGE"] == f"${{PYTHON_IMAGE:-{args['PYTHON_IMAGE']}}}", name
            continue
        assert DIGEST.search(svc["image"]) or re.fullmatch(r"\$\{\w+:-[^}]+\}", svc["image"]), \
            f"{name}: image {svc['image']} is neither pinned by digest nor a variable"
    pinned = "@sha256:" + "0123456789abcdef" * 4  # any digest: compose must hand it on unchanged
    cfg = _config(ZENOH_IMAGE="eclipse/zenoh:1.10.2" + pinned, PYTHON_IMAGE="python:3.11-slim" + pinned)
    assert cfg["services"]["zenohd"]["image"] == "eclipse/zenoh:1.10.2" + pinned
    for name in (*SERVICES, "bus-keys"):
        assert cfg["services"][name]["build"]["args"]["PYTHON_IMAGE"] == "python:3.11-slim" + pinned


MEASURED_PEAK_MIB = {"camera_replay": 104, "classifier": 185, "planner": 436, "tasker": 214, "robot_sim": 144, "panel": 119}
"""Peak RSS of each service under ``handover demo --no-telemetry --loop`` (45 s, the bundled
recording at 30 fps, 2 cores; psutil sampling every 0.2 s), when the limits were set. The
planner's with its numba sphere kernel compiled at start into an empty cache, as a container
does (372 MiB with the cache already filled; 248 before numba)."""


def _bytes(size: str | int) -> int:
    m = re.fullmatch(r"(\d+)([kmg]?)b?", str(size).lower())
    assert m, f"unreadable size {size!r}"
    return int(m[1]) * {"": 1, "k": 2**10, "m": 2**20, "g": 2**30}[m[2]]


def test_every_container_is_locked_down_and_limited(compose):
    for name, svc in compose["services"].items():
        assert svc.get("read_only") is True, f"{name}: the root file system is writable"
        assert svc.get("cap_drop") == ["ALL"], f"{name}: capabilities are not dropped"
        assert svc.get("cap_add", []) == (["CHOWN"] if name == "bus-keys" else []), f"{name} adds {svc.get('cap_add')}"
        assert "no-new-privileges:true" in svc.get("security_opt", []), name
        assert any(t.split(":")[0] == "/tmp" for t in svc.get("tmpfs", [])), f"{name}: no /tmp"
        assert 0 < float(svc["cpus"]) <= 2 and 0 < int(svc["pids_limit"]) <= 4096, name
        limit = _bytes(svc["mem_limit"])
        assert limit <= 2**30, f"{name}: {svc['mem_limit']}"
        if name in MEASURED_PEAK_MIB:  # room for its peak and for the health probe beside it
            assert limit >= 2 * MEASURED_PEAK_MIB[name] * 2**20, f"{name}: {svc['mem_limit']} for a {MEASURED_PEAK_MIB[name]} MiB peak"
        if name in SERVICES:
            assert svc.get("user") in (None, "1000", "1000:1000"), f"{name} runs as {svc.get('user')}"


def _settings_inside(svc: dict, monkeypatch) -> Settings:
    """The Settings a container of ``svc`` starts with: its compose environment, and the bus
    files its volume mounts taken as present."""
    for k, v in svc["environment"].items():
        monkeypatch.setenv(k, v)
    monkeypatch.setattr(Path, "is_file", lambda p: str(p) in ("/run/handover-bus/password", "/run/handover-bus/ca.pem") or os.path.isfile(p))
    s = Settings()
    monkeypatch.undo()
    return s


def test_what_the_panel_writes_goes_to_its_volume_and_the_image_prepares_it(compose, monkeypatch):
    """Only the panel writes files (its trial ledger and token, under the cache root); with a
    read-only root they must land on its own volume, which the image creates for its user."""
    from handover.services.panel.ledger import runs_dir, trials_path

    svc = compose["services"]["panel"]
    s = _settings_inside(svc, monkeypatch)
    volume_dirs = [t for t, v in _mounts(svc).items() if v == "panel-data"]
    assert volume_dirs == [str(s.cache_root())]
    for path in (runs_dir(s), trials_path(s)):
        assert Path(path).is_relative_to(volume_dirs[0]), path
    prep = next(ln for ln in _instructions() if "/var/lib/handover" in ln)
    assert "-o handover" in prep and _instructions().index(prep) < _instructions().index("USER handover")
    keys = compose["services"]["bus-keys"]["command"]
    uid = re.search(r"--uid (\d+)", next(ln for ln in _instructions() if "useradd" in ln))[1]
    assert keys[keys.index("--owner") + 1] == f"{uid}:{uid}"  # the image's user reads the password files


def test_the_tasker_journals_its_trial_on_its_own_volume(compose, monkeypatch):
    """The tasker's trial journal (a killed tasker's trial gets its record from it) lands on the
    tasker's volume, not on the read-only root where it could not be written (journal off)."""
    from handover.services.tasker.journal import journal_path

    svc = compose["services"]["tasker"]
    s = _settings_inside(svc, monkeypatch)
    volume_dirs = [t for t, v in _mounts(svc).items() if v == "tasker-data"]
    assert volume_dirs == [str(s.cache_root())]
    assert journal_path(s).is_relative_to(volume_dirs[0])
    assert svc.get("read_only", compose["services"]["panel"].get("read_only"))  # the root stays read-only


def _probe(svc: dict, env: dict, cwd: Path) -> subprocess.CompletedProcess:
    """Run a service's health check as Docker would (exec form), with ``env`` as its environment."""
    test = svc["healthcheck"]["test"]
    assert test[0] == "CMD" and test[1] == "python"
    base = {k: v for k, v in os.environ.items() if not k.startswith("HANDOVER_")}
    return subprocess.run([sys.executable, *test[2:]], env={**base, **env}, cwd=cwd, check=False, capture_output=True, text=True, timeout=30)


def test_each_service_is_healthy_while_its_own_heartbeat_reaches_the_router(compose, tmp_path, monkeypatch):
    """The probe, run against a router that bus-keys configured: healthy while the service's
    heartbeat arrives, unhealthy once it stops, whoever else still beats."""
    import json
    import threading
    import time

    import zenoh

    from handover.shared import access, topics
    from handover.shared.bus import Bus, free_port
    from handover.shared.messages import ServiceStatus
    from handover.shared.settings import BusSettings

    services = compose["services"]
    assert "healthcheck" not in services["bus-keys"]  # a one-shot job
    probes = {name: services[name]["healthcheck"] for name in SERVICES}
    for name, hc in probes.items():
        assert hc["retries"] >= 1 and hc["interval"] and hc["timeout"] and hc["start_period"], name
        if name != "panel":
            assert hc["test"] == probes["planner"]["test"], f"{name} probes differently"
    cell = services["bus-keys"]["environment"]["HANDOVER_CELL"]
    for s in SERVICES:
        (tmp_path / s).mkdir()
    monkeypatch.setenv("HANDOVER_CELL", cell)
    assert access.main(["compose", "--out", str(tmp_path)]) == 0
    conf = json.loads((tmp_path / "router" / "router.json5").read_text())
    router = zenoh.open(zenoh.Config.from_json5(json.dumps(_local(conf, tmp_path, port := free_port()))))
    endpoint = f'["tls/127.0.0.1:{port}"]'

    def beat(user: str, stop: threading.Event) -> threading.Thread:
        bus = Bus(Settings(cell=cell, bus=BusSettings(mode="client", connect=[f"tls/127.0.0.1:{port}"], user=user,
                                                      password_file=tmp_path / user / "password",
                                                      root_ca_file=tmp_path / user / "ca.pem")), user)

        def run():
            with bus:
                while not stop.is_set():
                    bus.publish(topics.STATUS, ServiceStatus(stamp_ns=time.time_ns(), cell=cell, service=user, pid=1, uptime_s=1.0),
                                service=user)
                    stop.wait(0.2)

        t = threading.Thread(target=run, daemon=True)
        t.start()
        return t

    env = {**services["planner"]["environment"], "HANDOVER_BUS__CONNECT": endpoint,
           "HANDOVER_BUS__PASSWORD_FILE": str(tmp_path / "planner" / "password"), "HANDOVER_HEARTBEAT_S": "0.5",
           "HANDOVER_BUS__ROOT_CA_FILE": str(tmp_path / "planner" / "ca.pem")}
    planner, tasker = threading.Event(), threading.Event()
    try:
        threads = [beat("planner", planner), beat("tasker", tasker)]
        up = _probe(services["planner"], env, tmp_path)
        assert up.returncode == 0, up.stderr
        planner.set()
        threads[0].join(5)
        down = _probe(services["planner"], env, tmp_path)
        assert down.returncode == 1, down.stderr  # the tasker still beats: not the planner's health
    finally:
        planner.set()
        tasker.set()
        router.close()
    gone = _probe(services["planner"], env, tmp_path)  # no router: every service is unhealthy
    assert gone.returncode != 0


def test_the_panel_is_healthy_while_it_answers_healthz(compose, cell, tmp_path):
    import threading

    import uvicorn

    from handover.services.panel.app import create_app
    from handover.services.panel.outbox import BusOutbox
    from handover.services.panel.store import PanelStore
    from handover.shared.bus import Bus, free_port, wait_for
    from handover.shared.health import HealthMonitor
    from handover.shared.settings import BusSettings

    svc = compose["services"]["panel"]
    port = free_port()
    settings = Settings(cell=cell, bus=BusSettings(listen=[f"tcp/127.0.0.1:{free_port()}"]))
    env = {"HANDOVER_PANEL__PORT": str(port)}
    with Bus(settings, "panel") as bus:
        health = HealthMonitor(bus)
        app = create_app(PanelStore(settings, health), BusOutbox(bus, health), "token")
        server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
        t = threading.Thread(target=server.run, daemon=True)
        t.start()
        try:
            assert wait_for(lambda: server.started, 15)
            up = _probe(svc, env, tmp_path)
            assert up.returncode == 0, up.stderr
        finally:
            server.should_exit = True
            t.join(10)
    down = _probe(svc, env, tmp_path)
    assert down.returncode == 1 and "Connection refused" in down.stderr
    assert svc["environment"]["HANDOVER_PANEL__PORT"] == str(Settings().panel.port)


def test_the_router_is_published_on_loopback_only_and_its_port_is_configurable(compose):
    ports = compose["services"]["zenohd"]["ports"]
    assert ports == ["127.0.0.1:7447:7447/tcp"]
    assert _config(ZENOH_HOST_PORT="17447")["services"]["zenohd"]["ports"] == ["127.0.0.1:17447:7447/tcp"]
    for name, svc in compose["services"].items():  # nothing listens beyond the host's loopback
        assert all(str(p).startswith("127.0.0.1:") for p in svc.get("ports", [])), name


def test_rerun_is_an_extra_the_image_installs_only_when_asked(compose, tmp_path):
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert not [d for d in project["dependencies"] if d.startswith("rerun")], "rerun-sdk is a hard dependency"
    extras = project["optional-dependencies"]
    assert [d for d in extras["telemetry"] if d.startswith("rerun-sdk")]
    assert "handover[telemetry]" in extras["dev"]  # the tests and `make demo` keep it
    for name in (*SERVICES, "bus-keys"):
        assert compose["services"][name]["build"]["args"]["TELEMETRY"] == "false", name
    assert _config(WITH_TELEMETRY="true")["services"]["panel"]["build"]["args"]["TELEMETRY"] == "true"
    # the install step, run as the build runs it, with a pip that only says what it was asked
    bin_ = tmp_path / "bin"
    bin_.mkdir()
    (bin_ / "pip").write_text('#!/bin/sh\necho "$@" >> "$PIP_LOG"\n')
    (bin_ / "pip").chmod(0o755)
    step = next(ln for ln in _instructions() if ln.startswith("RUN") and "pip install" in ln).removeprefix("RUN ")
    for value, args in (("false", "install ."), (_arg_defaults()["TELEMETRY"], "install ."), ("true", "install .[telemetry]")):
        log = tmp_path / f"pip-{value}.log"
        out = subprocess.run(["sh", "-c", step], env={"PATH": f"{bin_}:/usr/bin:/bin", "TELEMETRY": value, "PIP_LOG": str(log)},
                             check=False, capture_output=True, text=True, timeout=30)
        assert out.returncode == 0 and log.read_text().split("\n")[0] == args, (value, out.stderr)
    bad = subprocess.run(["sh", "-c", step], env={"PATH": f"{bin_}:/usr/bin:/bin", "TELEMETRY": "yes", "PIP_LOG": str(tmp_path / "x")},
                         check=False, capture_output=True, text=True, timeout=30)
    assert bad.returncode != 0 and "TELEMETRY must be true or false" in bad.stderr


def test_the_services_run_without_rerun_installed(tmp_path):
    """What the image without the extra holds: every service module and telemetry (off) import
    with rerun unavailable."""
    code = "\n".join([
        "import sys",
        "sys.modules.update({m: None for m in ('rerun', 'rerun_cli', 'rerun_bindings')})",  # import rerun -> ImportError
        "import importlib",
        *(f"importlib.import_module('handover.services.{s}.service')" for s in SERVICES),
        "from handover.shared.settings import Settings",
        "from handover.shared.telemetry import open_telemetry",
        "assert open_telemetry(Settings(), 'classifier') is not None",
        "assert not [m for m in sys.modules if m.startswith('rerun') and sys.modules[m] is not None]",
    ])
    base = {k: v for k, v in os.environ.items() if not k.startswith("HANDOVER_")}
    out = subprocess.run([sys.executable, "-c", code], env=base, cwd=tmp_path, check=False, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]


def test_the_franka_profile_runs_the_driver_in_robot_sims_place_with_its_host(compose, tmp_path):
    """``docker compose --profile franka up --scale robot_sim=0``: the Franka driver from its own
    image (franky in it), on the host's network, at FRANKA_HOST; plain ``up`` still runs robot_sim."""
    franka, robot_sim = compose["services"]["franka"], compose["services"]["robot_sim"]
    assert franka["profiles"] == ["franka"] and "profiles" not in robot_sim
    assert franka["image"] == "handover-franka:latest" != robot_sim["image"]  # never the shared image with franky in it
    assert franka["build"]["args"]["FRANKA"] == "true" and "FRANKA" not in robot_sim["build"]["args"]
    assert franka["network_mode"] == "host" and franka["command"] == ["python", "-m", "handover.services.franka"]
    env = franka["environment"]
    assert env["HANDOVER_FRANKA__HOST"] == "172.16.0.2"  # the usual address of Franka's control interface
    assert env["HANDOVER_FRANKA__MODEL"] == "panda" and env["HANDOVER_BUS__CONNECT"] == '["tls/127.0.0.1:7447"]'
    required = compose["services"]["panel"]["environment"]["HANDOVER_PANEL__REQUIRED"]
    assert yaml.safe_load(required) == Settings().panel.required  # the panel's default: robot_sim
    cfg = _config(FRANKA_HOST="10.0.0.7", FRANKA_MODEL="fr3", ROBOT_SERVICE="franka", ZENOH_HOST_PORT="17447")
    env = cfg["services"]["franka"]["environment"]
    assert env["HANDOVER_FRANKA__HOST"] == "10.0.0.7" and env["HANDOVER_FRANKA__MODEL"] == "fr3"
    assert env["HANDOVER_BUS__CONNECT"] == '["tls/127.0.0.1:17447"]'
    assert yaml.safe_load(cfg["services"]["panel"]["environment"]["HANDOVER_PANEL__REQUIRED"])[-1] == "franka"
    # the image's install step, as the build runs it: franky only when asked
    bin_ = tmp_path / "bin"
    bin_.mkdir()
    (bin_ / "pip").write_text('#!/bin/sh\necho "$@" >> "$PIP_LOG"\n')
    (bin_ / "pip").chmod(0o755)
    step = next(ln for ln in _instructions() if ln.startswith("RUN") and "pip install" in ln).removeprefix("RUN ")
    assert _arg_defaults()["FRANKA"] == "false"
    for tel, fr, args in (("false", "true", "install .[franka]"), ("true", "true", "install .[telemetry,franka]"),
                          ("false", "false", "install .")):
        log = tmp_path / f"pip-{tel}-{fr}.log"
        out = subprocess.run(["sh", "-c", step], env={"PATH": f"{bin_}:/usr/bin:/bin", "TELEMETRY": tel, "FRANKA": fr, "PIP_LOG": str(log)},
                             check=False, capture_output=True, text=True, timeout=30)
        assert out.returncode == 0 and log.read_text().split("\n")[0] == args, (tel, fr, out.stderr)
    bad = subprocess.run(["sh", "-c", step], env={"PATH": f"{bin_}:/usr/bin:/bin", "TELEMETRY": "false", "FRANKA": "yes",
                                                  "PIP_LOG": str(tmp_path / "y")}, check=False, capture_output=True, text=True, timeout=30)
    assert bad.returncode != 0 and "FRANKA must be true or false" in bad.stderr


def test_the_ros_profile_runs_the_bridge_with_foxglove_on_loopback(compose, tmp_path):
    """``docker compose --profile ros up``: the ROS 2 bridge (docs/ros2.md) from its own image
    (foxglove-sdk in it), joining zenohd as its own user, Foxglove published on the host's loopback."""
    bridge = compose["services"]["ros_bridge"]
    assert bridge["profiles"] == ["ros"] and bridge["image"] == "handover-ros:latest"
    assert bridge["build"]["args"]["ROS_BRIDGE"] == "true" and "ROS_BRIDGE" not in compose["services"]["panel"]["build"]["args"]
    assert bridge["command"] == ["python", "-m", "handover.services.ros_bridge"]
    env = bridge["environment"]
    assert env["HANDOVER_BUS__CONNECT"] == '["tls/zenohd:7447"]' and env["HANDOVER_ROS_BRIDGE__FOXGLOVE_HOST"] == "0.0.0.0"
    port = int(env["HANDOVER_ROS_BRIDGE__FOXGLOVE_PORT"])
    assert bridge["ports"] == [f"127.0.0.1:8765:{port}/tcp"]
    assert _config(FOXGLOVE_HOST_PORT="18765", ROS_DOMAIN_ID="7")["services"]["ros_bridge"]["environment"][
        "HANDOVER_ROS_BRIDGE__DOMAIN_ID"] == "7"
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert [d for d in extras["ros_bridge"] if d.startswith("foxglove-sdk")] and "handover[ros_bridge]" in extras["dev"]
    bin_ = tmp_path / "bin"
    bin_.mkdir()
    (bin_ / "pip").write_text('#!/bin/sh\necho "$@" >> "$PIP_LOG"\n')
    (bin_ / "pip").chmod(0o755)
    step = next(ln for ln in _instructions() if ln.startswith("RUN") and "pip install" in ln).removeprefix("RUN ")
    assert _arg_defaults()["ROS_BRIDGE"] == "false"
    for rb, args in (("true", "install .[ros_bridge]"), ("false", "install .")):
        log = tmp_path / f"pip-{rb}.log"
        out = subprocess.run(["sh", "-c", step], env={"PATH": f"{bin_}:/usr/bin:/bin", "TELEMETRY": "false", "ROS_BRIDGE": rb,
                                                      "PIP_LOG": str(log)}, check=False, capture_output=True, text=True, timeout=30)
        assert out.returncode == 0 and log.read_text().split("\n")[0] == args, (rb, out.stderr)
    # without the extra the bridge still imports (and bridges to ROS 2); only its Foxglove server needs it
    code = "import sys; sys.modules['foxglove'] = None; import handover.services.ros_bridge.service"
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, check=False, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
