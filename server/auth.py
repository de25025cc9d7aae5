"""Who may do what: bearer tokens with scopes and the maps they cover.

A tokens file is TOML with one `[[token]]` table per token:

    [[token]] name = "robot-1"            # who it is, for logs secret = "a long random string"
    scopes = ["read", "write"]  # read: queries; write: observations and poses; admin: create/delete
    maps maps = ["home", "lab-*"]    # shell-style globs of the map ids it covers agent = "robot-1"
    # optional: its writes must carry this agent_id

`admin` includes `write` and `read`; `write` does not include `read`. Missing or unknown token:
401. A valid token without the scope or the map: 403. A write whose agent_id is not the token's
  agent (when the token names one): 403.

The credential is `Bearer <secret>` on both transports: REST's `Authorization` header, and on the
zenoh bus the attachment of every query and put. What each operation needs is its `scope` in the
operation table (`tcsm.schemas.operations`), and both transports check it with `Authority`, so a
refusal has the same status and words on both."""

from __future__ import annotations

import fnmatch
import hmac
import tomllib
from dataclasses import dataclass
from pathlib import Path

SCOPES = ("read", "write", "admin")


class AuthError(Exception):
    """Refused: `status` is 401 (who are you?) or 403 (not allowed)."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.message = message


@dataclass(frozen=True)
class Token:
    name: str
    secret: str
    scopes: frozenset[str]
    maps: tuple[str, ...]
    agent: str | None = None

    def allows(self, scope: str) -> bool:
        return scope in self.scopes or "admin" in self.scopes

    def covers(self, map_id: str) -> bool:
        return any(fnmatch.fnmatchcase(map_id, pattern) for pattern in self.maps)


def load_tokens(path: Path) -> list[Token]:
    """The tokens of a tokens file; ValueError saying what is wrong with it."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except OSError as error:
        raise ValueError(f"cannot read the tokens file {path}: {error.strerror}") from None
    except tomllib.TOMLDecodeError as error:
        raise ValueError(f"the tokens file {path} is not valid TOML: {error}") from None
    tables = data.get("token")
    if not isinstance(tables, list) or not tables:
        raise ValueError(f"the tokens file {path} has no [[token]] tables")
    tokens, secrets = [], set()
    for n, table in enumerate(tables):
        where = f"{path}: token {n + 1}"
        unknown = set(table) - {"name", "secret", "scopes", "maps", "agent"}
        if unknown:
            raise ValueError(f"{where} has unknown keys {sorted(unknown)}")
        secret = table.get("secret")
        if not isinstance(secret, str) or len(secret) < 16:
            raise ValueError(f"{where}: secret must be a string of at least 16 characters")
        if secret in secrets:
            raise ValueError(f"{where}: the same secret is given twice")
        secrets.add(secret)
        scopes = table.get("scopes")
        if not isinstance(scopes, list) or not scopes or not set(scopes) <= set(SCOPES):
            raise ValueError(f"{where}: scopes must be a non-empty list of {', '.join(SCOPES)}")
        maps = table.get("maps", [])
        if not isinstance(maps, list) or not maps or not all(isinstance(m, str) for m in maps):
            raise ValueError(
                f'{where}: maps must be a non-empty list of map id globs ("*" for all)'
            )
        agent = table.get("agent")
        if agent is not None and not isinstance(agent, str):
            raise ValueError(f"{where}: agent must be a string")
        tokens.append(
            Token(
                str(table.get("name", f"token-{n + 1}")),
                secret,
                frozenset(scopes),
                tuple(maps),
                agent,
            )
        )
    return tokens


class Authority:
    """Checks requests against the tokens; with no tokens (a loopback server) it allows all."""

    def __init__(self, tokens: list[Token] | None) -> None:
        self.tokens = tokens

    @property
    def enabled(self) -> bool:
        return self.tokens is not None

    def identify(self, authorization: str | bytes | None) -> Token | None:
        """The token of a credential, `Bearer <secret>` (None when auth is off)."""
        if self.tokens is None:
            return None
        if isinstance(authorization, bytes):
            authorization = authorization.decode("utf-8", "replace")
        if not authorization or not authorization.startswith("Bearer "):
            raise AuthError(
                401,
                "this server needs a token: send 'Bearer <token>' as the Authorization header "
                "(REST) or as the attachment of the query or put (zenoh)",
            )
        secret = authorization[len("Bearer ") :].strip().encode()
        found = None
        for token in self.tokens:  # compare with every token, in constant time each
            if hmac.compare_digest(token.secret.encode(), secret):
                found = token
        if found is None:
            raise AuthError(401, "unknown token")
        return found

    def check(self, token: Token | None, scope: str, map_id: str | None = None) -> None:
        if token is None:
            return
        if not token.allows(scope):
            raise AuthError(403, f"token {token.name!r} lacks the {scope!r} scope")
        if map_id is not None and not token.covers(map_id):
            raise AuthError(403, f"token {token.name!r} does not cover map {map_id!r}")

    def check_agent(self, token: Token | None, agent_id: str) -> None:
        if token is not None and token.agent is not None and agent_id != token.agent:
            raise AuthError(
                403, f"token {token.name!r} writes as agent {token.agent!r}, not {agent_id!r}"
            )
