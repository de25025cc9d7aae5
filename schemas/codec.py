"""Wire codec of tcsm: msgpack or JSON trees in which numpy arrays travel as typed byte blobs.

A message is a tree of maps with string keys, lists, strings, integers, floats, booleans, null,
byte strings (msgpack only) and numpy arrays. An array is a map with exactly these three keys:

    {"dtype": "float32", "shape": [480, 640], "data": <1228800 bytes>}

- ``dtype``: one of ``bool uint8 int8 uint16 int16 uint32 int32 uint64 int64 float16 float32
  float64`` (numpy's names; ``bool`` is one byte holding 0 or 1; floats are IEEE 754).
- ``shape``: a list of 0 to 8 non-negative integers. ``[]`` is a scalar (one element); a 0 entry
  makes an empty array.
- ``data``: the elements in C (row-major, last index fastest) order, each little-endian, with no
  padding or header, so ``len(data) == prod(shape) * itemsize`` exactly (``prod([]) == 1``).
  In msgpack ``data`` is a bin. In JSON it is a string holding those bytes in base64 (RFC 4648
  standard alphabet ``A-Z a-z 0-9 + /``, ``=`` padding, no line breaks or whitespace).

Example: ``np.array([[1, 2], [3, 4]], np.uint16)`` is, in JSON,
``{"dtype": "uint16", "shape": [2, 2], "data": "AQACAAMABAA="}``.

Any map whose keys are exactly ``dtype``, ``shape`` and ``data`` is an array, and a malformed one
is an error, never a map; a map with fewer or more keys is an ordinary map. Also:

- map keys are strings; integers fit in int64 or uint64; nesting is at most MAX_DEPTH deep;
- msgpack ext types (timestamps included) are not used;
- JSON has no NaN or infinity outside arrays (floats inside arrays travel as bytes);
  msgpack floats outside arrays are float64 and may be NaN or infinite.

Every malformed input raises CodecError, whose message names the field path (``depth``,
``frames[2].labels``; the root is ``payload``) and says what is allowed.

Decoded arrays are zero-copy views of the received bytes and therefore read-only; call
``.copy()`` to get one you can write to.

Memory: ``unpackb`` and ``loads_json`` refuse, before decoding anything, input over ``max_bytes``
and input of more than ``max_elements`` elements (LimitError). Every value, map key and container
counts as one element (``{"a": [1, 2]}`` is five); an array counts as its map, keys, dtype, shape
list and shape entries (about ten), whatever its size. The Python objects of a decoded tree cost
up to about 70 bytes an element (an empty list is one byte on the wire and 56 in memory) plus the
bytes of its strings and arrays, so ``max_elements`` bounds what a hostile payload can expand to.
msgpack is counted by a scan of its headers that skips the bytes of strings and bins (about 0.1 us
an element, only for payloads longer than ``max_elements`` bytes, since every element takes at
least one); JSON by counting its ``,`` ``:`` ``[`` and ``{`` (an upper bound: those characters
inside strings count too). A msgpack length header cannot claim more elements than the payload
has bytes, and nesting is at most MAX_DEPTH deep (msgpack's own stack and Python's recursion limit
stop deeper input while it is decoded, at a cost of one container a level).
"""

from __future__ import annotations

import base64
import binascii
import json
import math
from collections.abc import Mapping
from typing import Any

import msgpack
import numpy as np

__all__ = [
    "ALLOWED_DTYPES",
    "ARRAY_KEYS",
    "DEFAULT_MAX_BYTES",
    "DEFAULT_MAX_ELEMENTS",
    "MAX_DEPTH",
    "MAX_NDIM",
    "CodecError",
    "LimitError",
    "array_from_wire",
    "array_to_wire",
    "check_elements",
    "dumps_json",
    "loads_json",
    "packb",
    "unpackb",
]

ALLOWED_DTYPES: tuple[str, ...] = (
    "bool",
    "uint8",
    "int8",
    "uint16",
    "int16",
    "uint32",
    "int32",
    "uint64",
    "int64",
    "float16",
    "float32",
    "float64",
)
ARRAY_KEYS = frozenset({"dtype", "shape", "data"})
MAX_NDIM = 8
MAX_DEPTH = 256
DEFAULT_MAX_BYTES = 256 * 2**20
DEFAULT_MAX_ELEMENTS = 16 * 2**20

_ROOT = "payload"
_INT_MIN = -(2**63)
_INT_MAX = 2**64 - 1
# numpy's dimensions and byte sizes are signed 64-bit.
_NUMPY_SIZE_LIMIT = 2**63 - 1
_ALLOWED_TEXT = ", ".join(ALLOWED_DTYPES)
_ENCODABLE_TEXT = (
    "dict with str keys, list, tuple, str, int, float, bool, None, bytes, numpy array or scalar"
)


class CodecError(ValueError):
    """A message that cannot be encoded or decoded; the text names the field and what is allowed."""


class LimitError(CodecError):
    """A payload over a decoding limit, refused before it is decoded: `limit` names the argument
    (``max_bytes`` or ``max_elements``), `allowed` its value and `found` what the payload has
    (for ``max_elements``, a lower bound: counting stops past the limit)."""

    def __init__(self, message: str, limit: str, allowed: int, found: int) -> None:
        super().__init__(message)
        self.limit, self.allowed, self.found = limit, allowed, found


# Paths are kept as (parent, part) links and formatted only when an error needs one.
def _child(path: tuple | None, key: str | int) -> tuple:
    return (path, key)


def _format_path(path: tuple | None) -> str:
    parts: list[str | int] = []
    while path is not None:
        path, part = path
        parts.append(part)
    out = ""
    for part in reversed(parts):
        if isinstance(part, int):
            out += f"[{part}]"
        elif part.isidentifier():
            out += f".{part}" if out else part
        else:
            out += f"[{json.dumps(part)}]"
    return out or _ROOT


# --------------------------------------------------------------------------- arrays


def array_to_wire(a: np.ndarray, *, binary: bool = True) -> dict:
    """Return the wire form of an array: data as little-endian C-order bytes, or base64 text."""
    return _array_to_wire(a, binary=binary, field="array", view=False)


def _array_to_wire(a: Any, *, binary: bool, field: str, view: bool = True) -> dict:
    if not isinstance(a, np.ndarray):
        raise CodecError(f"{field}: expected a numpy array, got {type(a).__name__}")
    name = a.dtype.name
    if name not in ALLOWED_DTYPES or a.dtype.fields is not None:
        raise CodecError(
            f"{field}: dtype {a.dtype.str!r} ({name}) is not allowed; allowed: {_ALLOWED_TEXT}"
        )
    if a.ndim > MAX_NDIM:
        raise CodecError(f"{field}: array has {a.ndim} dimensions; at most {MAX_NDIM} are allowed")
    little = np.ascontiguousarray(a.astype(a.dtype.newbyteorder("<"), copy=False))
    # Inside packb and dumps_json a view, not a copy: msgpack writes a buffer as bin, base64 reads
    # one.
    raw = (
        memoryview(little.reshape(-1).view(np.uint8)) if little.size and view else little.tobytes()
    )
    data: bytes | memoryview | str = raw if binary else base64.b64encode(raw).decode("ascii")
    return {"dtype": name, "shape": [int(n) for n in a.shape], "data": data}


def array_from_wire(obj: Any, *, field: str = "array") -> np.ndarray:
    """Return the read-only array that views a wire dict's data (bytes, or base64 str)."""
    return _array_from_wire(obj, field=field, form=None)


def _array_from_wire(obj: Any, *, field: str, form: str | None) -> np.ndarray:
    """Decode one wire array; form is "msgpack" (data must be bytes), "json" (str) or None."""
    if not isinstance(obj, Mapping):
        raise CodecError(
            f"{field}: an array must be a map with keys dtype, shape, data; "
            f"got {type(obj).__name__}"
        )
    keys = set(obj.keys())
    if keys != ARRAY_KEYS:
        missing = sorted(ARRAY_KEYS - keys)
        extra = sorted(str(k) for k in keys - ARRAY_KEYS)
        problems = []
        if missing:
            problems.append(f"missing {', '.join(missing)}")
        if extra:
            problems.append(f"unexpected {', '.join(extra)}")
        raise CodecError(
            f"{field}: an array must have exactly the keys dtype, shape, data "
            f"({'; '.join(problems)})"
        )

    name = obj["dtype"]
    if not isinstance(name, str) or name not in ALLOWED_DTYPES:
        raise CodecError(f"{field}: dtype {name!r} is not allowed; allowed: {_ALLOWED_TEXT}")
    dtype = np.dtype(name).newbyteorder("<")

    shape = obj["shape"]
    if not isinstance(shape, (list, tuple)):
        raise CodecError(
            f"{field}: shape must be a list of non-negative ints, got {type(shape).__name__}"
        )
    if len(shape) > MAX_NDIM:
        raise CodecError(
            f"{field}: shape has {len(shape)} dimensions; at most {MAX_NDIM} are allowed"
        )
    for i, n in enumerate(shape):
        if isinstance(n, (bool, np.bool_)) or not isinstance(n, (int, np.integer)) or n < 0:
            raise CodecError(
                f"{field}: shape[{i}] is {n!r}; shape entries must be non-negative ints"
            )
    shape = [int(n) for n in shape]
    count = math.prod(shape)
    nonzero_bytes = math.prod(n for n in shape if n) * dtype.itemsize
    if nonzero_bytes > _NUMPY_SIZE_LIMIT:
        raise CodecError(
            f"{field}: shape {shape} of {name} is too large; it must need fewer than 2**63 bytes"
        )

    data = obj["data"]
    if isinstance(data, str) and form != "msgpack":
        try:
            data = base64.b64decode(data, validate=True)
        except (binascii.Error, ValueError) as exc:
            raise CodecError(
                f"{field}: data is not valid base64 ({exc}); allowed: the standard "
                "alphabet A-Z a-z 0-9 + / with = padding, no whitespace"
            ) from None
        unit = "bytes after base64 decoding"
    elif isinstance(data, bytes) and form != "json":
        unit = "bytes"
    else:
        allowed = {"msgpack": "bytes (a msgpack bin)", "json": "a base64 str"}.get(
            form, "bytes (msgpack) or a base64 str (JSON)"
        )
        raise CodecError(f"{field}: data must be {allowed}, got {type(data).__name__}")

    need = count * dtype.itemsize
    if len(data) != need:
        raise CodecError(
            f"{field}: data has {len(data)} {unit} but shape {shape} of {name} needs {need}"
        )
    return np.frombuffer(data, dtype=dtype).reshape(shape)


# --------------------------------------------------------------------------- encoding


def _to_wire_tree(value: Any, path: tuple | None, depth: int, binary: bool) -> Any:
    """Return a copy of value made only of types msgpack (binary) or json can write."""
    if depth > MAX_DEPTH:
        raise CodecError(
            f"{_format_path(path)}: nested deeper than {MAX_DEPTH} levels "
            "(or the object contains itself)"
        )
    # bool before int: bool is an int subclass.
    if value is None or type(value) in (bool, str, float):
        pass
    elif isinstance(value, (bool, np.bool_)):
        value = bool(value)
    elif isinstance(value, str):
        value = str.__str__(value)
    elif isinstance(value, (int, np.integer)):
        value = int(value)
        if not _INT_MIN <= value <= _INT_MAX:
            raise CodecError(
                f"{_format_path(path)}: integer {value} is out of range; "
                "allowed: -2**63 to 2**64 - 1"
            )
    elif isinstance(value, float) or (
        isinstance(value, np.floating) and value.dtype.name in ALLOWED_DTYPES
    ):
        value = float(value)
    elif isinstance(value, np.ndarray):
        return _array_to_wire(value, binary=binary, field=_format_path(path))
    elif isinstance(value, (bytes, bytearray)):
        if not binary:
            raise CodecError(
                f"{_format_path(path)}: bytes cannot be written to JSON outside "
                "an array; send a uint8 array instead"
            )
        return bytes(value)
    elif isinstance(value, dict):
        if value.keys() == ARRAY_KEYS:
            # A hand-made wire dict: check it, then write it in this codec's form.
            field = _format_path(path)
            arr = _array_from_wire(value, field=field, form=None)
            return _array_to_wire(arr, binary=binary, field=field)
        out = {}
        for key, item in value.items():
            if not isinstance(key, str):
                raise CodecError(
                    f"{_format_path(path)}: map key {key!r} is a "
                    f"{type(key).__name__}; map keys must be str"
                )
            key = str.__str__(key)
            out[key] = _to_wire_tree(item, _child(path, key), depth + 1, binary)
        return out
    elif isinstance(value, (list, tuple)):
        return [
            _to_wire_tree(item, _child(path, i), depth + 1, binary) for i, item in enumerate(value)
        ]
    else:
        raise CodecError(
            f"{_format_path(path)}: cannot encode {type(value).__name__}; "
            f"allowed: {_ENCODABLE_TEXT}"
        )
    if not binary and isinstance(value, float) and not math.isfinite(value):
        raise CodecError(
            f"{_format_path(path)}: {value} cannot be written to JSON; "
            "allowed: finite floats (put NaN and infinity in an array)"
        )
    return value


def packb(obj: Any) -> bytes:
    """Encode a tree of dicts, lists, scalars, bytes and numpy arrays as msgpack."""
    tree = _to_wire_tree(obj, None, 0, binary=True)
    try:
        return msgpack.packb(tree, use_bin_type=True)
    except (ValueError, TypeError, OverflowError) as exc:
        # e.g. a str holding a lone surrogate, which UTF-8 cannot encode.
        raise CodecError(f"cannot encode as msgpack: {exc}") from None


def dumps_json(obj: Any) -> str:
    """Encode a tree of dicts, lists, scalars and numpy arrays as JSON (array data in base64)."""
    tree = _to_wire_tree(obj, None, 0, binary=False)
    return json.dumps(tree, allow_nan=False, separators=(",", ":"))


def encode_answer(answer: Any, *, as_msgpack: bool) -> bytes:
    """An answer as msgpack or JSON bytes: a wire tree (arrays allowed) through packb/dumps_json,
    a pydantic model (no arrays: JSON types only) by pydantic's and msgpack's compiled encoders,
    twenty times faster than walking its dump in Python (68k objects: 0.15 s, not 2.7 s). The
    msgpack is the same bytes; the JSON the same values (UTF-8 rather than \\u escapes, 1e-7
    rather than 1e-07)."""
    if not hasattr(answer, "model_dump_json"):
        return packb(answer) if as_msgpack else dumps_json(answer).encode()
    if as_msgpack:
        return msgpack.packb(answer.model_dump(mode="json"), use_bin_type=True)
    return answer.model_dump_json().encode()


# --------------------------------------------------------------------------- decoding


def _from_wire_tree(value: Any, path: tuple | None, depth: int, form: str) -> Any:
    """Turn the array dicts of a freshly decoded tree into arrays, in place, checking types."""
    if depth > MAX_DEPTH:
        raise CodecError(f"{_format_path(path)}: nested deeper than {MAX_DEPTH} levels")
    kind = type(value)
    if kind is dict:
        if value.keys() == ARRAY_KEYS:
            return _array_from_wire(value, field=_format_path(path), form=form)
        for key, item in value.items():
            if type(key) is not str:
                raise CodecError(
                    f"{_format_path(path)}: map key {key!r} is a "
                    f"{type(key).__name__}; map keys must be str"
                )
            if type(item) in (dict, list):
                value[key] = _from_wire_tree(item, _child(path, key), depth + 1, form)
            else:
                _check_scalar(item, path, key, form)
        return value
    if kind is list:
        for i, item in enumerate(value):
            if type(item) in (dict, list):
                value[i] = _from_wire_tree(item, _child(path, i), depth + 1, form)
            else:
                _check_scalar(item, path, i, form)
        return value
    _check_scalar(value, None, None, form)
    return value


def _check_scalar(value: Any, parent: tuple | None, key: str | int | None, form: str) -> None:
    kind = type(value)
    if kind in (str, float, bool) or value is None or (kind is bytes and form == "msgpack"):
        return
    path = parent if key is None else _child(parent, key)
    if kind is int:
        if not _INT_MIN <= value <= _INT_MAX:
            raise CodecError(
                f"{_format_path(path)}: integer {value} is out of range; "
                "allowed: -2**63 to 2**64 - 1"
            )
        return
    raise CodecError(
        f"{_format_path(path)}: {kind.__name__} values are not allowed in a "
        f"{form} message; allowed: map, list, str, int, float, bool, nil"
        + (", bin" if form == "msgpack" else "")
    )


def _check_size(n: int, max_bytes: int) -> None:
    if n > max_bytes:
        raise LimitError(
            f"payload has {n} bytes; at most max_bytes={max_bytes} are allowed",
            "max_bytes",
            max_bytes,
            n,
        )


def _too_many_elements(found: int, max_elements: int, counted: str = "") -> LimitError:
    return LimitError(
        f"payload has more than {max_elements} elements (values, map keys and "
        f"containers{counted}); "
        f"at most max_elements={max_elements} are allowed: send long lists of numbers as arrays",
        "max_elements",
        max_elements,
        found,
    )


def _msgpack_fixed_sizes() -> tuple[int, ...]:
    """Per first byte, the whole size of a scalar of fixed size (0: a container, str, bin or
    ext)."""
    sizes = [0] * 256
    for b in [*range(0x00, 0x80), *range(0xE0, 0x100), 0xC0, 0xC2, 0xC3]:
        sizes[b] = 1  # fixint, nil, false, true
    for b in range(0xA0, 0xC0):
        sizes[b] = 1 + (b & 0x1F)  # fixstr
    for b, size in {
        0xCA: 5,
        0xCB: 9,
        0xCC: 2,
        0xCD: 3,
        0xCE: 5,
        0xCF: 9,
        0xD0: 2,
        0xD1: 3,
        0xD2: 5,
        0xD3: 9,
        0xD4: 3,
        0xD5: 4,
        0xD6: 6,
        0xD7: 10,
        0xD8: 18,
    }.items():
        sizes[b] = size  # floats, ints, fixext
    return tuple(sizes)


_MSGPACK_FIXED = _msgpack_fixed_sizes()
# First byte -> (bytes of the length that follows, what the length counts): 0 bytes of data (str,
# bin), 1 bytes of data after a type byte (ext), 2 array elements, 3 map entries.
_MSGPACK_SIZED = {
    0xC4: (1, 0),
    0xC5: (2, 0),
    0xC6: (4, 0),
    0xC7: (1, 1),
    0xC8: (2, 1),
    0xC9: (4, 1),
    0xD9: (1, 0),
    0xDA: (2, 0),
    0xDB: (4, 0),
    0xDC: (2, 2),
    0xDD: (4, 2),
    0xDE: (2, 3),
    0xDF: (4, 3),
}


def _check_msgpack_elements(data: bytes | bytearray | memoryview, max_elements: int) -> None:
    """Count the elements of one msgpack object by its headers, without decoding it, and refuse
    it past max_elements. Malformed input (0xc1, truncation) ends the count: msgpack reports it."""
    if isinstance(data, memoryview):
        data = data.cast("B") if data.format != "B" else data
    fixed, sized = _MSGPACK_FIXED, _MSGPACK_SIZED
    n, i, elements, pending = len(data), 0, 0, 1
    while pending and i < n:
        b = data[i]
        elements += 1
        if elements > max_elements:
            raise _too_many_elements(elements, max_elements)
        pending -= 1
        size = fixed[b]
        if size:
            i += size
        elif b < 0xA0:  # fixmap (0x80-0x8f) or fixarray (0x90-0x9f)
            pending += 2 * (b & 0x0F) if b < 0x90 else b & 0x0F
            i += 1
        else:
            spec = sized.get(b)
            if spec is None:
                return
            width, kind = spec
            length = int.from_bytes(data[i + 1 : i + 1 + width], "big")
            i += 1 + width
            if kind == 0:
                i += length
            elif kind == 1:
                i += 1 + length
            else:
                pending += length if kind == 2 else 2 * length


def _check_json_elements(text: str | bytes | bytearray, max_elements: int) -> None:
    """Refuse JSON that may hold more than max_elements elements, by counting the characters that
    open or separate them (C-speed passes over the text, nothing decoded): an array or object of k >
    0 elements has its bracket and k - 1 commas, an object's entries one colon each. Those
    characters inside strings are counted too, so this is an upper bound (and exact without them).
    """

    def count(mark: str) -> int:
        return text.count(mark if isinstance(text, str) else mark.encode())

    bound = 1 + count(",") + count(":") + count("[") - count("[]") + count("{") - count("{}")
    if bound > max_elements:
        raise _too_many_elements(bound, max_elements, ", counted by the , : [ and { of the text")


def check_elements(
    payload: str | bytes | bytearray | memoryview, *, max_elements: int, form: str
) -> None:
    """Refuse (LimitError) a msgpack or JSON (`form`) payload of more than max_elements elements
    without decoding it: what unpackb and loads_json do first, for code that decodes JSON itself."""
    n = payload.nbytes if isinstance(payload, memoryview) else len(payload)
    if n <= max_elements:  # every element takes a byte at least
        return
    if form == "msgpack":
        _check_msgpack_elements(payload, max_elements)
    else:
        _check_json_elements(payload, max_elements)


def unpackb(
    data: bytes, *, max_bytes: int = DEFAULT_MAX_BYTES, max_elements: int = DEFAULT_MAX_ELEMENTS
) -> Any:
    """Decode msgpack made by packb (or any peer following the array form) into a tree; LimitError
    before decoding when it is over max_bytes or max_elements."""
    if isinstance(data, memoryview):
        n = data.nbytes
    elif isinstance(data, (bytes, bytearray)):
        n = len(data)
    else:
        raise CodecError(f"payload must be bytes, got {type(data).__name__}")
    _check_size(n, max_bytes)
    check_elements(data, max_elements=max_elements, form="msgpack")
    try:
        # No length header may claim more than the payload could hold, so a short hostile
        # payload cannot make msgpack preallocate a huge list, dict, str or bin.
        tree = msgpack.unpackb(
            data,
            raw=False,
            use_list=True,
            strict_map_key=True,
            max_str_len=n,
            max_bin_len=n,
            max_array_len=n,
            max_map_len=n // 2,
            max_ext_len=n,
        )
    except msgpack.StackError:
        raise CodecError("payload is not valid msgpack: nested too deeply") from None
    except msgpack.FormatError:
        raise CodecError("payload is not valid msgpack: reserved type byte 0xc1") from None
    except (ValueError, TypeError, OverflowError, msgpack.UnpackException) as exc:
        if "map key" in str(exc):
            raise CodecError(f"payload is not valid msgpack: {exc}; map keys must be str") from None
        raise CodecError(f"payload is not valid msgpack: {exc or type(exc).__name__}") from None
    return _from_wire_tree(tree, None, 0, "msgpack")


def _reject_constant(name: str) -> float:
    raise CodecError(f"payload is not valid JSON: {name} is not allowed; floats must be finite")


def _parse_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise CodecError(
            f"payload is not valid JSON: {text} overflows float64; floats must be finite"
        )
    return value


def loads_json(
    text: str | bytes,
    *,
    max_bytes: int = DEFAULT_MAX_BYTES,
    max_elements: int = DEFAULT_MAX_ELEMENTS,
) -> Any:
    """Decode JSON made by dumps_json (array data in base64) into a tree; LimitError before
    decoding when it is over max_bytes or may hold more than max_elements elements."""
    if isinstance(text, str):
        # UTF-8 is never shorter than the character count; encode only when it could matter.
        n = len(text)
        if n <= max_bytes and not text.isascii():
            n = len(text.encode("utf-8", errors="surrogatepass"))
    elif isinstance(text, (bytes, bytearray)):
        n = len(text)
    else:
        raise CodecError(f"payload must be str or bytes, got {type(text).__name__}")
    _check_size(n, max_bytes)
    check_elements(text, max_elements=max_elements, form="json")
    try:
        tree = json.loads(text, parse_constant=_reject_constant, parse_float=_parse_float)
    except CodecError:
        raise
    except RecursionError:
        raise CodecError("payload is not valid JSON: nested too deeply") from None
    except (ValueError, TypeError) as exc:
        raise CodecError(f"payload is not valid JSON: {exc}") from None
    return _from_wire_tree(tree, None, 0, "json")
