"""TLS on the router links (issue 13): the services verify the router, over real Zenoh sessions on loopback.

usrpwd authenticates only the side that opens a connection, so before TLS a process that held the
router's port first could pose as the router. Now ``handover up``'s router (and compose's
zenohd) present a certificate signed by a private CA generated beside the credentials, and every
session verifies it. tests/test_access.py runs the ACL's tests over TLS too; these check what
TLS itself adds: the files, a message through the TLS router, and the connections it refuses.
"""

from __future__ import annotations

import json
import stat
import time

import pytest

from handover.launcher import Launcher, endpoints, joining
from handover.shared import access, topics
from handover.shared.bus import Bus, BusError, free_port, free_port_block, wait_for, zenoh_config
from handover.shared.messages import Control
from handover.shared.settings import BusSettings, LauncherSettings, Settings

SETTLE_S = 0.5  # for declarations to reach the router and back
FILES = ("ca.pem", "ca.key", "router.pem", "router.key")


@pytest.fixture
def tls_router(cell, tmp_path):
    """A TLS router as ``handover up`` opens it (credentials and CA generated under ``tmp_path``);
    yields (port, credentials, the TlsFiles)."""
    path = access.credentials_path(Settings(cache_dir=tmp_path))
    creds = access.ensure_credentials(path)
    files = access.ensure_tls(access.tls_files(Settings(cache_dir=tmp_path)))
    port = free_port()
    router = access.Router(cell, [f"tls/127.0.0.1:{port}"], path, files)
    yield port, creds, files
    router.close()


def _client(cell, endpoint, user, password, ca=None) -> Bus:
    return Bus(Settings(cell=cell, bus=BusSettings(mode="client", connect=[endpoint], multicast_scouting=False, user=user,
                                                   password=password, root_ca_file=ca, connect_timeout_s=1.0)), user)


def test_services_join_the_launchers_tls_router_and_a_message_flows(cell, tmp_path):
    """The launcher's own path: it generates the CA, its router listens on tls/ endpoints, each
    child is handed a tls/ endpoint and the CA, and sessions that join the way the CLI does (by
    ``joining``, from a tcp/ endpoint or by the name ``localhost``) verify the router and talk."""
    base = free_port_block(len(topics.SERVICES))
    settings = Settings(cell=cell, cache_dir=tmp_path, launcher=LauncherSettings(base_port=base))
    launcher = Launcher(settings, ("tasker", "panel"))
    ca = tmp_path / "bus" / "ca.pem"
    assert all(ep.startswith("tls/127.0.0.1:") for ep in launcher.endpoints.values())
    env = launcher.children["tasker"].env
    assert env["HANDOVER_BUS__CONNECT"] == f'["{launcher.endpoints["tasker"]}"]' and env["HANDOVER_BUS__ROOT_CA_FILE"] == str(ca)
    child = Settings(cell=cell, bus=BusSettings(mode="client", connect=[launcher.endpoint("tasker")], user="tasker",
                                                password=env["HANDOVER_BUS__PASSWORD"], root_ca_file=ca))
    launcher.open_router()
    try:
        with Bus(child, "tasker") as tasker, \
                Bus(joining(Settings(cell=cell, cache_dir=tmp_path), endpoints(base).values()), "cli") as cli, \
                Bus(joining(Settings(cell=cell, cache_dir=tmp_path), [f"tls/localhost:{base + 1}"], "panel"), "panel") as panel:
            assert cli.settings.bus.connect[0].startswith("tls/") and cli.settings.bus.root_ca_file == ca
            got = []
            tasker.subscribe(topics.CONTROL, got.append)
            time.sleep(SETTLE_S)
            cli.publish(topics.CONTROL, Control(stamp_ns=1, action="pause"))
            panel.publish(topics.CONTROL, Control(stamp_ns=2, action="resume"))
            assert wait_for(lambda: len(got) == 2, 5), got
            assert sorted(c.stamp_ns for c in got) == [1, 2]
    finally:
        launcher.stop()


def test_plain_tcp_to_the_tls_router_is_refused(cell, tls_router):
    port, creds, files = tls_router
    with pytest.raises(BusError, match=f"cannot join the bus at tcp/127.0.0.1:{port} as tasker"):
        _client(cell, f"tcp/127.0.0.1:{port}", "tasker", creds["tasker"])  # the right password, the wrong protocol
    with _client(cell, f"tls/127.0.0.1:{port}", "tasker", creds["tasker"], files.ca) as ok:  # the same, over TLS
        assert list(ok._session.info.routers_zid())


def test_a_client_that_trusts_another_ca_does_not_connect(cell, tls_router, tmp_path):
    """What TLS is for: a router whose certificate is not from the CA a service trusts -- here,
    ours seen by a client holding a second, unrelated CA -- is refused, whatever it accepts."""
    port, creds, _ = tls_router
    other = access.ensure_tls(access.TlsFiles.beside(tmp_path / "other" / "credentials"))
    with pytest.raises(BusError, match="as tasker"):
        _client(cell, f"tls/127.0.0.1:{port}", "tasker", creds["tasker"], other.ca)


def test_the_ca_and_router_certificate_are_generated_once_and_private(tmp_path):
    from cryptography import x509

    creds = tmp_path / "cache" / "bus" / "credentials"
    files = access.ensure_tls(access.TlsFiles.beside(creds))
    folder = creds.parent
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    for name in FILES:
        assert stat.S_IMODE((folder / name).stat().st_mode) == 0o600, name
    first = {n: (folder / n).read_bytes() for n in FILES}
    assert access.ensure_tls(files) == files
    assert {n: (folder / n).read_bytes() for n in FILES} == first  # reused, not regenerated
    cert = x509.load_pem_x509_certificate(first["router.pem"])
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert san.get_values_for_type(x509.DNSName) == ["localhost"] and [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
    access.check_tls(files)

    access.ensure_tls(files, access.COMPOSE_HOSTS)  # a name more: the router's certificate is reissued, the CA kept
    assert (folder / "ca.pem").read_bytes() == first["ca.pem"] and (folder / "router.pem").read_bytes() != first["router.pem"]
    san = x509.load_pem_x509_certificate((folder / "router.pem").read_bytes()).extensions.get_extension_for_class(
        x509.SubjectAlternativeName).value
    assert "zenohd" in san.get_values_for_type(x509.DNSName)
    access.check_tls(files)


def test_bad_tls_files_get_one_line_errors(tmp_path, cell):
    files = access.ensure_tls(access.TlsFiles.beside(tmp_path / "bus" / "credentials"))
    files.key.chmod(0o644)
    with pytest.raises(access.AccessError, match=rf"the bus TLS key {files.key} is readable by others \(mode 644\): chmod 600"):
        access.ensure_tls(files)
    files.key.chmod(0o600)
    files.cert.write_text("not a certificate\n")
    with pytest.raises(access.AccessError, match=rf"the bus TLS file {files.cert} is not a PEM certificate"):
        access.ensure_tls(files)
    with pytest.raises(access.AccessError, match=rf"{files.cert} is not a PEM certificate"):  # the router says so before listening
        access.ensure_credentials(tmp_path / "bus" / "credentials")
        access.Router(cell, [f"tls/127.0.0.1:{free_port()}"], tmp_path / "bus" / "credentials", files)
    files.cert.unlink()
    with pytest.raises(access.AccessError, match=rf"cannot read the bus TLS file {files.cert}"):
        access.check_tls(files)
    other = access.ensure_tls(access.TlsFiles.beside(tmp_path / "other" / "credentials"))
    files.cert.write_bytes(other.cert.read_bytes())
    files.key.write_bytes(other.key.read_bytes())
    with pytest.raises(access.AccessError, match=rf"{files.cert} is not signed by {files.ca}"):
        access.check_tls(files)
    with pytest.raises(access.AccessError, match="a tls/ endpoint needs the router's CA.*HANDOVER_BUS__ROOT_CA_FILE"):
        zenoh_config(BusSettings(mode="client", connect=["tls/127.0.0.1:1"]))


def test_tls_can_be_turned_off_for_plain_tcp(cell, tmp_path, monkeypatch):
    monkeypatch.setenv("HANDOVER_BUS__TLS", "false")
    settings = Settings(cell=cell, cache_dir=tmp_path)
    assert settings.bus.tls is False
    launcher = Launcher(settings, ("tasker",))
    assert all(ep.startswith("tcp/") for ep in launcher.endpoints.values()) and launcher.tls is None
    assert "HANDOVER_BUS__ROOT_CA_FILE" not in launcher.children["tasker"].env
    assert launcher.children["tasker"].env["HANDOVER_BUS__TLS"] == "false"
    cli = joining(settings, endpoints(settings.launcher.base_port).values())
    assert cli.bus.connect[0].startswith("tcp/") and cli.bus.root_ca_file is None
    assert not (tmp_path / "bus" / "ca.pem").exists()  # nothing generated that nothing uses


def test_compose_keys_hold_zenohds_name(tmp_path, cell):
    from cryptography import x509

    (tmp_path / "tasker").mkdir()
    access.write_compose_keys(tmp_path, cell)
    cert = x509.load_pem_x509_certificate((tmp_path / "router" / "router.pem").read_bytes())
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert set(san.get_values_for_type(x509.DNSName)) == {"zenohd", "localhost"}
    assert (tmp_path / "tasker" / "ca.pem").read_bytes() == (tmp_path / "router" / "ca.pem").read_bytes()
    access.write_compose_keys(tmp_path, cell, "tcp/0.0.0.0:7447")  # plain: no TLS section for zenohd
    assert "link" not in json.loads((tmp_path / "router" / "router.json5").read_text())["transport"]
