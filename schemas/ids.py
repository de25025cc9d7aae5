"""Map, agent and server ids: one rule for all of them, safe as a zenoh key chunk and a file
name."""

from __future__ import annotations

import re

# Not "." or "..": an id is a path segment of the REST routes (and of files named after maps).
ID_CHARS = r"(?!\.\.?$)[A-Za-z0-9_.\-]{1,128}"
# as the OpenAPI schema says it (ECMA `$` never matches before a newline)
ID_PATTERN = f"^{ID_CHARS}$"
ID_RULE = (
    "1-128 characters of letters, digits, '-', '_' or '.', not '.' or '..' (safe as a zenoh "
    "key chunk)"
)
_ID = re.compile(ID_CHARS)


def is_valid_id(value) -> bool:
    """Whether `value` is a valid id: the whole string, so "home\\n" is not "home"."""
    return isinstance(value, str) and _ID.fullmatch(value) is not None
