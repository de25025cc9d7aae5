"""deploy/: the fleet's zenoh router config, for real: TLS with mutual authentication and
user/password on loopback, with certificates made here by openssl; and the other deploy files."""

from __future__ import annotations

import shutil
import subprocess
import time
from pathlib import Path

import pytest
import zenoh
from server_process import ServerProcess, free_port

from tcsm.client import MapClient, TcsmError
from tcsm.schemas import keys
from tcsm.schemas.zenoh_config import zenoh_config

DEPLOY = Path(__file__).parent.parent / "deploy"


def openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


def make_certificates(folder: Path) -> None:
    """A CA, a router certificate for 127.0.0.1 and a client certificate, all signed by the CA."""
    openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca-key.pem", "-out", "ca.pem", "-days",
            "2", "-subj", "/CN=tcsm test CA", "-addext", "basicConstraints=critical,CA:TRUE",
            "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=folder)
    for name, extensions in [("router", "subjectAltName=IP:127.0.0.1,DNS:localhost\nextendedKeyUsage=serverAuth,"
                                        "clientAuth\nbasicConstraints=CA:FALSE\n"),
                             ("robot", "subjectAltName=DNS:robot-1\nextendedKeyUsage=clientAuth\n"
                                       "basicConstraints=CA:FALSE\n")]:
        (folder / f"{name}.ext").write_text(extensions)
        openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}-key.pem", "-out", f"{name}.csr", "-subj",
                f"/CN={name}", cwd=folder)
        openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca-key.pem", "-CAcreateserial",
                "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext", cwd=folder)


def client_config(endpoint: str, folder: Path, *, user: str | None, password: str | None,
                  certificate: bool = True) -> zenoh.Config:
    tls = {"root_ca_certificate": str(folder / "ca.pem"), "enable_mtls": certificate}
    if certificate:
        tls |= {"connect_certificate": str(folder / "robot.pem"), "connect_private_key": str(folder / "robot-key.pem")}
    settings = {"transport/link/tls": tls}
    if user is not None:
        settings["transport/auth/usrpwd"] = {"user": user, "password": password}
    return zenoh_config("client", connect=[endpoint], settings=settings)


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is needed to make the test certificates")
def test_the_fleet_router_config_lets_in_only_clients_with_certificate_and_password(tmp_path):
    make_certificates(tmp_path)
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    text = (DEPLOY / "zenoh-router.json5").read_text()
    for placeholder, actual in [("/etc/tcsm/tls/ca.pem", tmp_path / "ca.pem"),
                                ("/etc/tcsm/tls/router.pem", tmp_path / "router.pem"),
                                ("/etc/tcsm/tls/router-key.pem", tmp_path / "router-key.pem"),
                                ("/etc/tcsm/zenoh-users.txt", DEPLOY / "zenoh-users.txt"),
                                ("tls/0.0.0.0:7447", endpoint)]:
        assert placeholder in text, placeholder
        text = text.replace(placeholder, str(actual))
    (tmp_path / "router.json5").write_text(text)
    server = ServerProcess(tmp_path / "tcsm.db", "--zenoh-config", str(tmp_path / "router.json5"))
    try:
        MapClient.http(server.url).create_map("home")
        # With the certificate and a user's password: in, and the ACL lets it query.
        session = zenoh.open(client_config(endpoint, tmp_path, user="robot-1", password="change-me-robot-1"))
        try:
            with MapClient.zenoh(session=session, timeout_s=10) as client:
                assert client.stats("home").id == "home"
                # The ACL keeps agents from creating maps (admin is for servers).
                with pytest.raises(TcsmError):
                    client.transport.call("create_map", "lab", body={})
            assert [m["id"] for m in MapClient.http(server.url).transport.call("list_maps")["maps"]] == ["home"]
        finally:
            session.close()
        # Without a password, with a wrong one, without a client certificate: not in.
        for options in [dict(user=None, password=None), dict(user="robot-1", password="wrong"),
                        dict(user="robot-1", password="change-me-robot-1", certificate=False)]:
            started = time.monotonic()
            with pytest.raises(zenoh.ZError):
                zenoh.open(client_config(endpoint, tmp_path, **options)).close()
            assert time.monotonic() - started < 30
    finally:
        server.stop()


def test_the_other_deploy_files_name_what_exists():
    unit = (DEPLOY / "tcsm.service").read_text()
    assert "ExecStart=/usr/local/bin/tcsm serve" in unit and "KillSignal=SIGTERM" in unit
    container = (DEPLOY / "Containerfile").read_text()
    for folder in ("schemas", "server", "client", "agent"):
        assert f"COPY {folder} {folder}" in container
    assert 'CMD ["tcsm", "serve"]' in container
    users = (DEPLOY / "zenoh-users.txt").read_text().split()
    router = (DEPLOY / "zenoh-router.json5").read_text()
    for line in users:
        assert f'"{line.split(":")[0]}"' in router, line
    assert keys.delta("m").replace("/m/", "/*/") in router  # the delta key the ACL speaks of
