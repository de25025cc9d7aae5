"""deploy/: the fleet's zenoh router config, for real: TLS with mutual authentication and
user/password on loopback, with certificates made here by openssl; the Containerfile's settings
and the systemd unit's command as shipped, with tokens, reached from this machine's own
non-loopback address (it never leaves the machine); and the other deploy files."""

from __future__ import annotations

import json
import os
import posixpath
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import sysconfig
import time
import tomllib
from pathlib import Path

import httpx
import pytest
import zenoh
from server_process import CLEAN_EXIT, STARTUP_TIMEOUT_S, ServerProcess, free_port, wait_until

from tcsm.client import MapClient, NoServerError, TcsmError
from tcsm.schemas.zenoh_config import credentials, zenoh_config
from tcsm.server.bus import own_security
from tcsm.server.settings import ServerSettings, load_settings
from tcsm.server.store import Store

ROOT = Path(__file__).parent.parent
DEPLOY = ROOT / "deploy"
PYPROJECT_PACKAGE_FOLDERS = sorted(
    set(
        tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"][
            "package-dir"
        ].values()
    )
)


def openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


def make_certificates(folder: Path, router_ip: str = "127.0.0.1") -> None:
    """A CA, a router certificate for 127.0.0.1 (and `router_ip`) and a client certificate, all
    signed by the CA."""
    openssl(
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "ca-key.pem",
        "-out",
        "ca.pem",
        "-days",
        "2",
        "-subj",
        "/CN=tcsm test CA",
        "-addext",
        "basicConstraints=critical,CA:TRUE",
        "-addext",
        "keyUsage=critical,keyCertSign,cRLSign",
        cwd=folder,
    )
    for name, extensions in [
        (
            "router",
            f"subjectAltName=IP:127.0.0.1,IP:{router_ip},DNS:localhost\n"
            "extendedKeyUsage=serverAuth,clientAuth\nbasicConstraints=CA:FALSE\n",
        ),
        (
            "robot",
            "subjectAltName=DNS:robot-1\nextendedKeyUsage=clientAuth\nbasicConstraints=CA:FALSE\n",
        ),
    ]:
        (folder / f"{name}.ext").write_text(extensions)
        openssl(
            "req",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-keyout",
            f"{name}-key.pem",
            "-out",
            f"{name}.csr",
            "-subj",
            f"/CN={name}",
            cwd=folder,
        )
        openssl(
            "x509",
            "-req",
            "-in",
            f"{name}.csr",
            "-CA",
            "ca.pem",
            "-CAkey",
            "ca-key.pem",
            "-CAcreateserial",
            "-out",
            f"{name}.pem",
            "-days",
            "2",
            "-extfile",
            f"{name}.ext",
            cwd=folder,
        )


def client_config(
    endpoint: str, folder: Path, *, token: str | None, certificate: bool = True
) -> zenoh.Config:
    """A robot's session: the CA, its certificate (unless not), and its tcsm token (unless None)."""
    tls = {"root_ca_certificate": str(folder / "ca.pem"), "enable_mtls": certificate}
    if certificate:
        tls |= {
            "connect_certificate": str(folder / "robot.pem"),
            "connect_private_key": str(folder / "robot-key.pem"),
        }
    return zenoh_config(
        "client",
        connect=[endpoint],
        settings={"transport/link/tls": tls, **(credentials(token) if token else {})},
    )


def write_router_config(folder: Path, listen: str) -> Path:
    """deploy/zenoh-router.json5 with the test's certificates and `listen` for its endpoint."""
    text = (DEPLOY / "zenoh-router.json5").read_text()
    for placeholder, actual in [
        ("/etc/tcsm/tls/ca.pem", folder / "ca.pem"),
        ("/etc/tcsm/tls/router.pem", folder / "router.pem"),
        ("/etc/tcsm/tls/router-key.pem", folder / "router-key.pem"),
        ("tls/0.0.0.0:7447", listen),
    ]:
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
needs_own_address = pytest.mark.skipif(
    OWN_ADDRESS is None, reason="this machine has no non-loopback address"
)
needs_openssl = pytest.mark.skipif(
    shutil.which("openssl") is None, reason="openssl makes the test certificates"
)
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
    return subprocess.run(
        [sys.executable, "-m", "tcsm.schemas.cli", "serve", "--port", str(free_port()), *args],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, **(env or {})},
    )


def refused_then_allowed(client: MapClient, map_id: str) -> None:
    with pytest.raises(TcsmError) as refused:
        client.stats(map_id)
    assert refused.value.status == 401 and "needs a token" in refused.value.detail


def test_the_bus_refuses_to_listen_beyond_loopback_without_tokens(tmp_path):
    exposed = serve("--db", str(tmp_path / "a.db"), "--zenoh-listen", f"tcp/0.0.0.0:{free_port()}")
    assert exposed.returncode == 2
    assert (
        "refusing to listen for zenoh on tcp/0.0.0.0:" in exposed.stderr
        and "--tokens-file" in exposed.stderr
    )
    # A zenoh config without endpoints: a router listens on tcp/[::]:7447, every interface.
    (tmp_path / "bare.json5").write_text("{ mode: 'router' }")
    bare = serve("--db", str(tmp_path / "a.db"), "--zenoh-config", str(tmp_path / "bare.json5"))
    assert bare.returncode == 2 and "tcp/[::]:7447" in bare.stderr
    assert not (tmp_path / "a.db").exists()  # refused before anything was made


@needs_openssl
def test_an_endpoint_the_zenoh_config_does_not_allow_is_one_line_not_a_crash(tmp_path):
    """The Containerfile's TCSM_ZENOH_LISTEN (tcp) with the router config (TLS only)."""
    config = write_router_config(tmp_path, f"tls/127.0.0.1:{free_port()}")
    result = serve(
        "--db",
        str(tmp_path / "a.db"),
        "--zenoh-config",
        str(config),
        "--tokens-file",
        str(tmp_path / "tokens.toml"),
        env={"TCSM_ZENOH_LISTEN": f'["tcp/127.0.0.1:{free_port()}"]'},
    )
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert (
        "uses a protocol the zenoh config" in result.stderr
        and "transport/link/protocols: tls" in result.stderr
    )


def containerfile() -> list[tuple[str, str]]:
    """deploy/Containerfile's instructions, (keyword, the rest), continuation lines joined."""
    text = (DEPLOY / "Containerfile").read_text().replace("\\\n", " ")
    return [
        (line.split(None, 1)[0], line.split(None, 1)[1])
        for line in text.splitlines()
        if line.strip() and not line.startswith("#")
    ]


def containerfile_env() -> dict[str, str]:
    """The ENV instructions of deploy/Containerfile, as the container gets them."""
    return {
        name: value
        for keyword, rest in containerfile()
        if keyword == "ENV"
        for name, value in (word.split("=", 1) for word in shlex.split(rest))
    }


def containerfile_command() -> list[str]:
    (command,) = [json.loads(rest) for keyword, rest in containerfile() if keyword == "CMD"]
    return command


@needs_own_address
def test_the_containerfile_settings_refuse_a_client_without_a_token_from_the_network(tmp_path):
    env = containerfile_env()
    assert env["TCSM_ZENOH_LISTEN"] == '["tcp/0.0.0.0:7447"]'
    assert containerfile_command() == ["tcsm", "serve", "--config", "/etc/tcsm/tcsm.toml"]
    assert load_settings(DEPLOY / "tcsm.toml").host == "0.0.0.0"  # the image's /etc/tcsm/tcsm.toml
    (tmp_path / "tokens.toml").write_text(TOKENS)
    zenoh_port = free_port()
    # The volume and the tokens file the container is run with (/data, /etc/tcsm/tokens.toml).
    env |= {
        "TCSM_DB": str(tmp_path / "tcsm.db"),
        "TCSM_TOKENS_FILE": str(tmp_path / "tokens.toml"),
        "TCSM_ZENOH_LISTEN": env["TCSM_ZENOH_LISTEN"].replace("7447", str(zenoh_port)),
    }
    server = ServerProcess(
        tmp_path / "tcsm.db", "--zenoh", "--config", str(DEPLOY / "tcsm.toml"), env=env
    )
    url, endpoint = f"http://{OWN_ADDRESS}:{server.port}", f"tcp/{OWN_ADDRESS}:{zenoh_port}"
    try:
        MapClient.http(url, token=ADMIN).create_map("home")
        with MapClient.http(url) as nobody:
            refused_then_allowed(nobody, "home")
        # the bus lets no session without a token on at all (zenoh's authentication)
        with pytest.raises(NoServerError, match="authenticate with one of its tokens"):
            MapClient.zenoh(connect=[endpoint], timeout_s=10, retries=0)
        with MapClient.zenoh(connect=[endpoint], token=ROBOT, timeout_s=10) as robot:
            assert robot.stats("home").id == "home"
            with pytest.raises(TcsmError) as refused:
                robot.transport.call("delete_map", "home")
            assert refused.value.status == 403 and "lacks the 'admin' scope" in refused.value.detail
        assert MapClient.http(url, token=ADMIN).stats("home").id == "home"
    finally:
        server.stop()
    # Without a tokens file the same settings do not start.
    untokened = tmp_path / "untokened.toml"
    untokened.write_text(
        (DEPLOY / "tcsm.toml").read_text().replace("\ntokens_file =", "\n# tokens_file =")
    )
    env.pop("TCSM_TOKENS_FILE")
    result = serve("--config", str(untokened), env=env)
    assert result.returncode == 2 and "not a loopback address" in result.stderr, result.stderr


def unit_command() -> list[str]:
    """The systemd unit's ExecStart, as words."""
    (line,) = [
        line
        for line in (DEPLOY / "tcsm.service").read_text().splitlines()
        if line.startswith("ExecStart=")
    ]
    return shlex.split(line[len("ExecStart=") :])


@needs_openssl
@needs_own_address
def test_the_systemd_unit_as_shipped_needs_tokens_and_refuses_a_client_without_one(tmp_path):
    command = unit_command()
    assert command[:2] == ["/usr/local/bin/tcsm", "serve"]
    make_certificates(tmp_path, router_ip=OWN_ADDRESS)
    zenoh_port = free_port()
    files = {
        "/etc/tcsm/zenoh-router.json5": str(
            write_router_config(tmp_path, f"tls/0.0.0.0:{zenoh_port}")
        ),
        "/etc/tcsm/tcsm.toml": str(tmp_path / "tcsm.toml"),
    }
    args = [files.get(word, word) for word in command[2:]]
    assert len([a for a in args if a.startswith(str(tmp_path))]) == 2  # both files the unit names
    (tmp_path / "tokens.toml").write_text(TOKENS)
    # A site's tcsm.toml without tokens: the router config listens on every interface, so no start.
    (tmp_path / "tcsm.toml").write_text(f'db = "{tmp_path / "tcsm.db"}"\n')
    result = serve(*args)
    assert result.returncode == 2 and f"tls/0.0.0.0:{zenoh_port}" in result.stderr
    (tmp_path / "tcsm.toml").write_text(
        f'db = "{tmp_path / "tcsm.db"}"\ntokens_file = "{tmp_path / "tokens.toml"}"\n'
        'host = "0.0.0.0"\n'
    )
    server = ServerProcess(tmp_path / "tcsm.db", *args)
    endpoint = f"tls/{OWN_ADDRESS}:{zenoh_port}"
    try:
        MapClient.http(server.url, token=ADMIN).create_map("home")
        # Through the router's TLS, but with no tcsm token: not on the bus at all.
        with pytest.raises(zenoh.ZError):
            zenoh.open(client_config(endpoint, tmp_path, token=None)).close()
        session = zenoh.open(client_config(endpoint, tmp_path, token=ROBOT))
        try:
            with MapClient.zenoh(session=session, token=ROBOT, timeout_s=10) as robot:
                assert robot.stats("home").id == "home"
        finally:
            session.close()
    finally:
        server.stop()


@needs_openssl
def test_the_router_config_with_tokens_lets_in_only_clients_with_a_certificate_and_a_token(
    tmp_path,
):
    make_certificates(tmp_path)
    endpoint = f"tls/127.0.0.1:{free_port()}"
    write_router_config(tmp_path, endpoint)
    (tmp_path / "tokens.toml").write_text(TOKENS)
    server = ServerProcess(
        tmp_path / "tcsm.db",
        "--zenoh-config",
        str(tmp_path / "router.json5"),
        "--tokens-file",
        str(tmp_path / "tokens.toml"),
    )
    try:
        MapClient.http(server.url, token=ADMIN).create_map("home")
        # With the certificate and a token: in, and the token decides what it may do.
        session = zenoh.open(client_config(endpoint, tmp_path, token=ROBOT))
        try:
            with MapClient.zenoh(session=session, token=ROBOT, timeout_s=10) as client:
                assert client.stats("home").id == "home"
                with pytest.raises(TcsmError) as refused:
                    client.transport.call("create_map", "lab", body={})
                assert refused.value.status == 403
            assert [m.id for m in MapClient.http(server.url, token=ADMIN).list_maps()] == ["home"]
        finally:
            session.close()
        # Without a token, with a wrong one, without a client certificate: not in.
        for options in [
            dict(token=None),
            dict(token="not-a-token-0123456789"),
            dict(token=ROBOT, certificate=False),
        ]:
            started = time.monotonic()
            with pytest.raises(zenoh.ZError):
                zenoh.open(client_config(endpoint, tmp_path, **options)).close()
            assert time.monotonic() - started < 30
    finally:
        server.stop()


def test_a_zenoh_config_with_its_own_users_or_rules_is_refused_beside_a_tokens_file(tmp_path):
    (tmp_path / "tokens.toml").write_text(TOKENS)
    for name, section in [
        (
            "acl",
            '"access_control": {"enabled": true, "default_permission": "allow", "rules": [], '
            '"subjects": [], "policies": []}',
        ),
        ("users", '"transport": {"auth": {"usrpwd": {"user": "me", "password": "pw"}}}'),
    ]:
        (tmp_path / f"{name}.json5").write_text("{" + section + "}")
        result = serve(
            "--zenoh",
            "--zenoh-config",
            str(tmp_path / f"{name}.json5"),
            "--tokens-file",
            str(tmp_path / "tokens.toml"),
            "--db",
            str(tmp_path / "tcsm.db"),
        )
        expected = "access_control" if name == "acl" else "transport/auth/usrpwd"
        assert result.returncode == 2 and f"has its own {expected}" in result.stderr, result.stderr
        assert "Traceback" not in result.stderr
    # Without tokens the file is the fleet's own affair, and the server starts.
    server = ServerProcess(
        tmp_path / "tcsm.db",
        "--zenoh-config",
        str(tmp_path / "acl.json5"),
        "--zenoh-listen",
        f"tcp/127.0.0.1:{free_port()}",
    )
    try:
        assert MapClient.http(server.url).list_maps() == []
    finally:
        server.stop()


def test_the_other_deploy_files_name_what_exists():
    unit = (DEPLOY / "tcsm.service").read_text()
    assert "ExecStart=/usr/local/bin/tcsm serve" in unit and "KillSignal=SIGTERM" in unit
    # the tokens decide
    assert own_security(ServerSettings(zenoh_config=DEPLOY / "zenoh-router.json5")) == []


def image_path(image: Path, path: str, workdir: str = "/") -> Path:
    """Where the image's `path` (absolute, or relative to `workdir`) lies in `image`, its filesystem
    here."""
    return image / posixpath.join(workdir, path).lstrip("/")


def fresh_venv_seeing_this_environment(venv: Path) -> None:
    """A venv with nothing installed (not even pip) whose path ends with this environment's
    site-packages, so its pip and the dependencies are found without an index. A .pth line adds a
    path without running that folder's own .pth files, so this checkout's editable tcsm (a .pth
    finder) stays out: the venv's tcsm is whatever is installed into it."""
    subprocess.run(
        [sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120
    )
    (site_packages,) = (venv / "lib").glob("python*/site-packages")
    paths = sorted({sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]})
    (site_packages / "this-environment.pth").write_text("\n".join(paths) + "\n")


@pytest.mark.slow
def test_the_container_image_installs_from_what_its_copy_lines_copy_and_serves(tmp_path):
    """The Containerfile's Python part as the image builds it: only what its COPY lines copy, put
    where they put it (under `image`, the image's filesystem here), then its RUN line's `pip install
    .` into a fresh venv, then its CMD with its ENV against a fresh database. The base image cannot
    be pulled here, so the venv sees this environment's packages for the dependencies (no index is
    asked, no network used): what is tested is that tcsm itself builds, installs and serves from
    the copied files alone."""
    image, workdir, ran_pip = tmp_path / "image", "/", False
    venv = tmp_path / "venv"
    for keyword, rest in containerfile():
        if keyword == "WORKDIR":
            workdir = rest.strip()
            image_path(image, workdir).mkdir(parents=True, exist_ok=True)
        elif keyword == "COPY":
            *sources, destination = shlex.split(rest)
            target = image_path(image, destination, workdir)
            for source in sources:
                into = target / Path(source).name if destination.endswith("/") else target
                into.parent.mkdir(parents=True, exist_ok=True)
                (shutil.copytree if (ROOT / source).is_dir() else shutil.copy)(ROOT / source, into)
        elif keyword == "RUN":
            assert rest.startswith("pip install --no-cache-dir . &&"), rest
            fresh_venv_seeing_this_environment(venv)
            installed = subprocess.run(
                [
                    str(venv / "bin" / "python"),
                    "-m",
                    "pip",
                    "install",
                    "--no-cache-dir",
                    "--no-index",
                    "--no-build-isolation",
                    ".",
                ],
                cwd=image_path(image, workdir),
                capture_output=True,
                text=True,
                timeout=600,
                check=False,
            )
            assert installed.returncode == 0, installed.stdout[-3000:] + installed.stderr[-3000:]
            ran_pip = True
    assert ran_pip
    # Every package pyproject.toml maps was copied (the image once lacked bench/ and could not
    # build).
    for folder in PYPROJECT_PACKAGE_FOLDERS:
        assert (image_path(image, "/src") / folder).is_dir(), (
            f"the Containerfile does not COPY {folder}/"
        )
    # The venv's tcsm is the one installed from the copy, static files and all, not this checkout's.
    where = subprocess.run(
        [
            str(venv / "bin" / "python"),
            "-c",
            "import tcsm.server, tcsm.bench; print(tcsm.server.__file__)",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    ).stdout.strip()
    assert (
        where.startswith(str(venv)) and (Path(where).parent / "static" / "index.html").is_file()
    ), where
    # The CMD with the ENV, the image's paths mapped; the tokens file and the port as `podman run`
    # gives them.
    (image / "etc/tcsm/tokens.toml").write_text(TOKENS)
    command = containerfile_command()
    assert command[0] == "tcsm"
    arguments = [
        str(image_path(image, a)) if a.startswith("/") and image_path(image, a).exists() else a
        for a in command[1:]
    ]
    port, zenoh_port = free_port(), free_port()
    env = {
        **os.environ,
        **containerfile_env(),
        "TCSM_PORT": str(port),
        "TCSM_TOKENS_FILE": str(image / "etc/tcsm/tokens.toml"),
    }
    env["TCSM_ZENOH_LISTEN"] = env["TCSM_ZENOH_LISTEN"].replace("7447", str(zenoh_port))
    data = image_path(image, workdir)
    server = subprocess.Popen(
        [str(venv / "bin" / "tcsm"), *arguments],
        cwd=data,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    url = f"http://127.0.0.1:{port}"
    try:

        def answers() -> bool:
            assert server.poll() is None, server.stdout.read()
            try:
                return httpx.get(f"{url}/healthz", timeout=1.0).status_code == 200
            except httpx.TransportError:
                return False

        wait_until(answers, STARTUP_TIMEOUT_S, "the container's tcsm serve answering /healthz")
        with MapClient.http(url) as nobody:
            refused_then_allowed(nobody, "home")  # every interface, so tokens
        with MapClient.http(url, token=ADMIN) as admin:
            admin.create_map("home")
            assert admin.stats("home").id == "home"
        assert "tcsm dashboard" in httpx.get(f"{url}/", timeout=10).text.lower()
        assert httpx.get(f"{url}/docs", timeout=10).status_code == 200
    finally:
        server.send_signal(signal.SIGTERM)
        try:
            said = server.communicate(timeout=60)[0]
        except subprocess.TimeoutExpired:
            server.kill()
            raise
    assert server.returncode in CLEAN_EXIT.values(), said
    assert "Traceback" not in said and f"tcsm serve: tcsm.db on http://0.0.0.0:{port}" in said, said
    with Store(data / "tcsm.db") as store:  # the map is in the volume's database, checkpointed
        assert store.map_ids() == ["home"]


def test_the_sample_settings_file_lists_every_setting_with_its_default_and_loads():
    """deploy/tcsm.toml, which the systemd unit and the container read: every setting once, each
    with its description; its values are the defaults but for the two a fleet's server changes."""
    text = (DEPLOY / "tcsm.toml").read_text()
    comments = " ".join(
        line.lstrip("# ").strip() for line in text.splitlines() if line.startswith("#")
    )
    written = tomllib.loads(text)
    deployed = {"host": "0.0.0.0", "tokens_file": "/etc/tcsm/tokens.toml"}
    for name, field in ServerSettings.model_fields.items():
        assert " ".join(field.description.split()) in comments, (
            f"deploy/tcsm.toml does not describe {name}"
        )
        lines = re.findall(rf"^(#? ?){name} = ", text, re.M)
        assert len(lines) == 1, f"deploy/tcsm.toml names {name} {len(lines)} times"
        if name in deployed:
            assert written[name] == deployed[name]
        elif field.default is None:
            assert name not in written and lines == ["# "], (
                f"{name} has no default to write: commented out"
            )
        else:
            default = str(field.default) if isinstance(field.default, Path) else field.default
            assert written[name] == default, (
                f"deploy/tcsm.toml sets {name} = {written[name]!r}, not its default"
            )
    assert set(written) <= set(ServerSettings.model_fields)
    settings = load_settings(DEPLOY / "tcsm.toml")
    assert settings.host == "0.0.0.0" and settings.tokens_file == Path("/etc/tcsm/tokens.toml")
    assert "--config /etc/tcsm/tcsm.toml" in " ".join(unit_command())
    assert "--config /etc/tcsm/tcsm.toml" in " ".join(containerfile_command())
    assert ("COPY", "deploy/tcsm.toml /etc/tcsm/tcsm.toml") in containerfile()
