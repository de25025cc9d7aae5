"""Proof that an answer or a delta comes from the server: Ed25519 signatures.

On a bus without tokens anyone may declare a queryable on a map's keys or put on its delta key, so
a reply or a delta is the server's only if it carries the server's signature. The server signs
every reply and every delta it sends with its key (kept in its database, so it survives
restarts); a client given the server's public key (`server_key`, `ed25519:<base64>`, which
`tcsm serve` logs and `/healthz` answers, over a channel the client trusts) refuses what is not
signed by it. What is signed is a SHA-256 digest of the key expression, the query's nonce (a
random string the client sends with each query, so an old reply cannot be replayed as a new
one; empty for deltas, which their seqs order) and the payload. Error replies carry no
signature (zenoh's error replies have no attachment): a forged error denies an answer, it cannot
forge one.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import secrets
from collections.abc import Iterable

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

KEY_PREFIX = "ed25519:"
NONCE_PARAMETER = "nonce"  # the query parameter that carries the client's nonce
SIGNATURE_BYTES = 64


def new_private_key() -> bytes:
    """32 random bytes: a new server's signing key."""
    return Ed25519PrivateKey.generate().private_bytes_raw()


def new_nonce() -> str:
    return secrets.token_hex(16)


def _digest(key_expr: str, nonce: str, payload: bytes) -> bytes:
    digest = hashlib.sha256()
    digest.update(f"tcsm-signed\n{key_expr}\n{nonce}\n".encode())
    digest.update(payload)
    return digest.digest()


class Signer:
    """The server's side: signs with its private key, shows its public key."""

    def __init__(self, private_key: bytes) -> None:
        self._key = Ed25519PrivateKey.from_private_bytes(private_key)
        self.public_key = (
            KEY_PREFIX + base64.b64encode(self._key.public_key().public_bytes_raw()).decode()
        )

    def sign(self, key_expr: str, payload: bytes, nonce: str = "") -> bytes:
        return self._key.sign(_digest(key_expr, nonce, payload))


def parse_public_key(text: str) -> Ed25519PublicKey:
    """`ed25519:<base64 of 32 bytes>` as a key; ValueError naming the form otherwise."""
    if not isinstance(text, str) or not text.startswith(KEY_PREFIX):
        raise ValueError(
            f"a server key is {KEY_PREFIX}<base64 of 32 bytes> (as tcsm serve logs it), got "
            f"{text!r}"
        )
    try:
        raw = base64.b64decode(text[len(KEY_PREFIX) :], validate=True)
    except binascii.Error:
        raise ValueError(
            f"a server key is {KEY_PREFIX}<base64 of 32 bytes>; {text!r} is not base64"
        ) from None
    if len(raw) != 32:
        raise ValueError(
            f"a server key is {KEY_PREFIX}<base64 of 32 bytes>; {text!r} holds {len(raw)} bytes"
        )
    return Ed25519PublicKey.from_public_bytes(raw)


class Verifier:
    """The client's side: is this signed by one of the servers it trusts?"""

    def __init__(self, public_keys: str | Iterable[str]) -> None:
        texts = [public_keys] if isinstance(public_keys, str) else list(public_keys)
        if not texts:
            raise ValueError("server_key: give at least one key")
        self._keys = [parse_public_key(text) for text in texts]

    def verify(
        self, key_expr: str, payload: bytes, signature: bytes | None, nonce: str = ""
    ) -> bool:
        if signature is None or len(signature) != SIGNATURE_BYTES:
            return False
        digest = _digest(key_expr, nonce, payload)
        for key in self._keys:
            try:
                key.verify(signature, digest)
                return True
            except InvalidSignature:
                continue
        return False
