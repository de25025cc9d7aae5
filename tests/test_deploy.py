"""deploy/: the fleet's zenoh router config, for real: TLS with mutual authentication and
user/password on loopback, with certificates made here by openssl; the Containerfile's settings
and the systemd unit's command as shipped, with tokens, reached from this machine's own
non-loopback address (it never leaves the machine); and the other deploy files."""

from __future__ import annotations

import os
import shlex
import shutil
import socket
import subprocess
import sys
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


def make_certificates(folder: Path, router_ip: str = "127.0.0.1") -> None:
    """A CA, a router certificate for 127.0.0.1 (and `router_ip`) and a client certificate, all
    signed by the CA."""
    openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca-key.pem", "-out", "ca.pem", "-days",
            "2", "-subj", "/CN=tcsm test CA", "-addext", "basicConstraints=critical,CA:TRUE",
            "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=folder)
    for name, extensions in [("router", f"subjectAltName=IP:127.0.0.1,IP:{router_ip},DNS:localhost\n"
                                        "extendedKeyUsage=serverAuth,"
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


def write_router_config(folder: Path, listen: str) -> Path:
    """deploy/zenoh-router.json5 with the test's certificates and `listen` for its endpoint."""
    text = (DEPLOY / "zenoh-router.json5").read_text()
    for placeholder, actual in [("/etc/tcsm/tls/ca.pem", folder / "ca.pem"),
                                ("/etc/tcsm/tls/router.pem", folder / "router.pem"),
                                ("/etc/tcsm/tls/router-key.pem", folder / "router-key.pem"),
                                ("/etc/tcsm/zenoh-users.txt", DEPLOY / "zenoh-users.txt"),
                                ("tls/0.0.0.0:7447", listen)]:
        assert placeholder in text, placeholder
        text = text.replace(placeholder, str(actual))
    (folder / "router.json5").write_text(text)
    return folder / "router.json5"


def own_address() -> str | None:
    """This machine's address on its default route (a UDP connect sends nothing), or None."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.connect(("192.0.2.1", 9))
        except OSError:
            return None
        address = probe.getsockname()[0]
    return None if address.startswith("127.") or address == "0.0.0.0" else address


OWN_ADDRESS = own_address()
needs_own_address = pytest.mark.skipif(OWN_ADDRESS is None, reason="this machine has no non-loopback address")
needs_openssl = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl makes the test certificates")
TOKENS = """
[[token]]
name = "robot-1"
secret = "robot-1-secret-0123456789"
scopes = ["read", "write"]
maps = ["*"]
agent = "robot-1"

[[token]]
name = "admin"
secret = "admin-secret-0123456789"
scopes = ["admin"]
maps = ["*"]
"""
ROBOT, ADMIN = "robot-1-secret-0123456789", "admin-secret-0123456789"


def serve(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    """A `tcsm serve` expected to refuse to start: its exit status and what it said."""
    return subprocess.run([sys.executable, "-m", "tcsm.schemas.cli", "serve", "--port", str(free_port()), *args],
                          capture_output=True, text=True, timeout=60, env={**os.environ, **(env or {})})


def refused_then_allowed(client: MapClient, map_id: str) -> None:
    with pytest.raises(TcsmError) as refused:
        client.stats(map_id)
    assert refused.value.status == 401 and "needs a token" in refused.value.detail


def test_the_bus_refuses_to_listen_beyond_loopback_without_tokens(tmp_path):
    exposed = serve("--db", str(tmp_path / "a.db"), "--zenoh-listen", f"tcp/0.0.0.0:{free_port()}")
    assert exposed.returncode == 2
    assert "refusing to listen for zenoh on tcp/0.0.0.0:" in exposed.stderr and "--tokens-file" in exposed.stderr
    # A zenoh config without endpoints: a router listens on tcp/[::]:7447, every interface.
    (tmp_path / "bare.json5").write_text("{ mode: 'router' }")
    bare = serve("--db", str(tmp_path / "a.db"), "--zenoh-config", str(tmp_path / "bare.json5"))
    assert bare.returncode == 2 and "tcp/[::]:7447" in bare.stderr
    assert not (tmp_path / "a.db").exists()  # refused before anything was made


@needs_openssl
def test_an_endpoint_the_zenoh_config_does_not_allow_is_one_line_not_a_crash(tmp_path):
    """The Containerfile's TCSM_ZENOH_LISTEN (tcp) with the router config (TLS only)."""
    config = write_router_config(tmp_path, f"tls/127.0.0.1:{free_port()}")
    result = serve("--db", str(tmp_path / "a.db"), "--zenoh-config", str(config), "--tokens-file",
                   str(tmp_path / "tokens.toml"), env={"TCSM_ZENOH_LISTEN": f'["tcp/127.0.0.1:{free_port()}"]'})
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "uses a protocol the zenoh config" in result.stderr and "transport/link/protocols: tls" in result.stderr


def containerfile_env() -> dict[str, str]:
    """The ENV instruction of deploy/Containerfile, as the container gets it."""
    text = (DEPLOY / "Containerfile").read_text().replace("\\\n", " ")
    (line,) = [line for line in text.splitlines() if line.startswith("ENV ")]
    return dict(word.split("=", 1) for word in shlex.split(line[len("ENV "):]))


@needs_own_address
def test_the_containerfile_settings_refuse_a_client_without_a_token_from_the_network(tmp_path):
    env = containerfile_env()
    assert env["TCSM_HOST"] == "0.0.0.0" and env["TCSM_ZENOH_LISTEN"] == '["tcp/0.0.0.0:7447"]'
    (tmp_path / "tokens.toml").write_text(TOKENS)
    zenoh_port = free_port()
    env |= {"TCSM_DB": str(tmp_path / "tcsm.db"), "TCSM_TOKENS_FILE": str(tmp_path / "tokens.toml"),
            "TCSM_ZENOH_LISTEN": env["TCSM_ZENOH_LISTEN"].replace("7447", str(zenoh_port))}
    server = ServerProcess(tmp_path / "tcsm.db", "--zenoh", env=env)
    url, endpoint = f"http://{OWN_ADDRESS}:{server.port}", f"tcp/{OWN_ADDRESS}:{zenoh_port}"
    try:
        MapClient.http(url, token=ADMIN).create_map("home")
        with MapClient.http(url) as nobody:
            refused_then_allowed(nobody, "home")
        with MapClient.zenoh(connect=[endpoint], timeout_s=10, retries=0) as nobody:
            refused_then_allowed(nobody, "home")
            with pytest.raises(TcsmError) as refused:
                nobody.transport.call("delete_map", "home")
            assert refused.value.status == 401
        with MapClient.zenoh(connect=[endpoint], token=ROBOT, timeout_s=10) as robot:
            assert robot.stats("home").id == "home"
            with pytest.raises(TcsmError) as refused:
                robot.transport.call("delete_map", "home")
            assert refused.value.status == 403 and "lacks the 'admin' scope" in refused.value.detail
        assert MapClient.http(url, token=ADMIN).stats("home").id == "home"
    finally:
        server.stop()
    # Without the tokens file the same settings do not start.
    env.pop("TCSM_TOKENS_FILE")
    result = serve(env=env)
    assert result.returncode == 2 and "not a loopback address" in result.stderr


def unit_command() -> list[str]:
    """The systemd unit's ExecStart, as words."""
    (line,) = [line for line in (DEPLOY / "tcsm.service").read_text().splitlines() if line.startswith("ExecStart=")]
    return shlex.split(line[len("ExecStart="):])


@needs_openssl
@needs_own_address
def test_the_systemd_unit_as_shipped_needs_tokens_and_refuses_a_client_without_one(tmp_path):
    command = unit_command()
    assert command[:2] == ["/usr/local/bin/tcsm", "serve"]
    make_certificates(tmp_path, router_ip=OWN_ADDRESS)
    zenoh_port = free_port()
    files = {"/etc/tcsm/zenoh-router.json5": str(write_router_config(tmp_path, f"tls/0.0.0.0:{zenoh_port}")),
             "/etc/tcsm/tcsm.toml": str(tmp_path / "tcsm.toml")}
    args = [files.get(word, word) for word in command[2:]]
    assert len([a for a in args if a.startswith(str(tmp_path))]) == 2  # both files the unit names
    (tmp_path / "tokens.toml").write_text(TOKENS)
    # A site's tcsm.toml without tokens: the router config listens on every interface, so no start.
    (tmp_path / "tcsm.toml").write_text(f'db = "{tmp_path / "tcsm.db"}"\n')
    result = serve(*args)
    assert result.returncode == 2 and f"tls/0.0.0.0:{zenoh_port}" in result.stderr
    (tmp_path / "tcsm.toml").write_text(f'db = "{tmp_path / "tcsm.db"}"\ntokens_file = "{tmp_path / "tokens.toml"}"\n'
                                        'host = "0.0.0.0"\n')
    server = ServerProcess(tmp_path / "tcsm.db", *args)
    endpoint = f"tls/{OWN_ADDRESS}:{zenoh_port}"
    try:
        MapClient.http(server.url, token=ADMIN).create_map("home")
        # Through the router's TLS and password, but with no tcsm token: refused by tcsm.
        session = zenoh.open(client_config(endpoint, tmp_path, user="robot-1", password="change-me-robot-1"))
        try:
            with MapClient.zenoh(session=session, timeout_s=10, retries=0) as nobody:
                refused_then_allowed(nobody, "home")
            with MapClient.zenoh(session=session, token=ROBOT, timeout_s=10) as robot:
                assert robot.stats("home").id == "home"
        finally:
            session.close()
    finally:
        server.stop()


@needs_openssl
def test_the_fleet_router_config_lets_in_only_clients_with_certificate_and_password(tmp_path):
    make_certificates(tmp_path)
    endpoint = f"tls/127.0.0.1:{free_port()}"
    write_router_config(tmp_path, endpoint)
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
