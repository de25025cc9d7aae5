"""`tcsm serve`: run the map service (REST over uvicorn) until SIGINT or SIGTERM."""

from __future__ import annotations

import argparse
import logging
import sys
import typing
from pathlib import Path

from pydantic import ValidationError

from tcsm.server.settings import ServerSettings, load_settings


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "serve",
        help="run the map server (REST API)",
        description="Serve the maps of one SQLite file over HTTP. Settings come from these flags, "
        "then TCSM_* environment variables, then --config's TOML file, then the defaults.",
    )
    parser.add_argument(
        "--config",
        type=Path,
        default=None,
        metavar="FILE",
        help="a TOML file of settings (keys as the setting names), e.g. tcsm.toml",
    )
    for name, field in ServerSettings.model_fields.items():
        help_text = f"{field.description} (default: {field.default})"
        if field.annotation in (bool, bool | None):
            parser.add_argument(
                _flag(name),
                dest=name,
                action=argparse.BooleanOptionalAction,
                default=None,
                help=help_text,
            )
            continue
        if typing.get_origin(field.annotation) is list:
            parser.add_argument(
                _flag(name),
                dest=name,
                action="append",
                default=None,
                metavar="ENDPOINT"
                if name.startswith("zenoh")
                else name.split("_")[-1].upper()[:-1],
                help=help_text + "; repeat for several",
            )
            continue
        choices = (
            typing.get_args(field.annotation)
            if typing.get_origin(field.annotation) is typing.Literal
            else None
        )
        parser.add_argument(
            _flag(name),
            dest=name,
            default=None,
            choices=choices,
            metavar=None if choices else name.split("_")[-1].upper(),
            help=help_text,
        )
    parser.set_defaults(func=run)


def start_lines(settings, server_key: str) -> str:
    """What `tcsm serve` prints when it starts: where its database, dashboard, docs and bus are,
    and the key that signs what it sends on the bus."""
    host = f"[{settings.host}]" if ":" in settings.host else settings.host
    url = f"http://{host}:{settings.port}"
    lines = [
        f"tcsm serve: {settings.db} on {url}",
        f"  dashboard: {url}/",
        f"  API docs:  {url}/docs and {url}/redoc",
    ]
    if settings.zenoh:
        from tcsm.server.bus import session_endpoints

        listen, connect = session_endpoints(settings)
        lines.append(
            f"  zenoh:     router listening on {', '.join(listen) or 'nothing'}"
            + (f", connecting to {', '.join(connect)}" if connect else "")
        )
        lines.append(f"  signed by: {server_key}")
    else:
        lines.append("  zenoh:     off (--no-zenoh)")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    flags = {name: getattr(args, name) for name in ServerSettings.model_fields}
    try:
        settings = load_settings(args.config, **flags)
    except (ValidationError, ValueError) as error:
        print(f"tcsm serve: invalid settings: {error}", file=sys.stderr)
        return 2
    if not settings.loopback and settings.tokens_file is None and not settings.insecure:
        print(
            f"tcsm serve: refusing to serve on {settings.host}, which is not a loopback address, "
            "without "
            "access tokens: give --tokens-file FILE (see docs/SERVER.md, Access), or --insecure to "
            "serve every map to anyone who can reach this address",
            file=sys.stderr,
        )
        return 2
    if settings.zenoh:
        from tcsm.server.bus import check_session

        try:
            check_session(settings)
        except ValueError as error:
            print(f"tcsm serve: {error}", file=sys.stderr)
            return 2
    import uvicorn

    from tcsm.schemas.signing import Signer
    from tcsm.server.app import create_app, open_store
    from tcsm.server.connections import protocol_class
    from tcsm.server.store import StoreError

    logging.basicConfig(
        level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    try:
        app = create_app(settings)
    except ValueError as error:
        print(f"tcsm serve: {error}", file=sys.stderr)
        return 2
    try:
        # Here, not in the lifespan: a refused database (claimed by another server, a newer schema,
        # not SQLite, no permission) is then one line and exit status 1, not a traceback from
        # uvicorn's startup, and the claim is taken before anything touches the file.
        app.state.store = store = open_store(settings)
    except StoreError as error:
        print(f"tcsm serve: {error}", file=sys.stderr)
        return 1
    try:
        print(start_lines(settings, Signer(store.signing_key()).public_key), flush=True)
        uvicorn.run(
            app,
            host=settings.host,
            port=settings.port,
            log_level=settings.log_level,
            workers=1,
            timeout_graceful_shutdown=10,
            timeout_keep_alive=settings.keep_alive_timeout_s,
            http=protocol_class(settings),
        )
    except StoreError as error:
        print(f"tcsm serve: {error}", file=sys.stderr)
        return 1
    finally:
        store.close()  # done already by the lifespan unless uvicorn never started it
    return 0
