"""Round trips and rejections of the wire codec (tcsm.schemas.codec)."""

from __future__ import annotations

import base64
import json
import math
import tracemalloc

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from tcsm.schemas.codec import (
    ALLOWED_DTYPES,
    DEFAULT_MAX_BYTES,
    MAX_DEPTH,
    CodecError,
    LimitError,
    array_from_wire,
    array_to_wire,
    dumps_json,
    encode_answer,
    loads_json,
    packb,
    unpackb,
)

SETTINGS = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
SHAPES = hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=5)


def dtypes(byteorders: str = "<>") -> st.SearchStrategy[np.dtype]:
    """Every allowed dtype, in each of the given byte orders where byte order means something."""
    out = set()
    for name in ALLOWED_DTYPES:
        for order in byteorders:
            out.add(np.dtype(name).newbyteorder(order))
    return st.sampled_from(sorted(out, key=str))


def any_array(byteorders: str = "<>") -> st.SearchStrategy[np.ndarray]:
    return dtypes(byteorders).flatmap(lambda dt: hnp.arrays(dt, SHAPES))


def assert_same_array(got: np.ndarray, want: np.ndarray) -> None:
    """Same dtype name, shape and bits (so NaN payloads and -0.0 count)."""
    assert isinstance(got, np.ndarray)
    assert got.dtype.name == want.dtype.name
    assert got.shape == want.shape
    le = want.dtype.newbyteorder("<")
    assert got.astype(le).tobytes() == want.astype(le).tobytes()
    if want.dtype.kind == "f":
        np.testing.assert_array_equal(got, want)  # NaN-aware value equality as well


def assert_message(exc: pytest.ExceptionInfo, *needles: str) -> None:
    text = str(exc.value)
    for needle in needles:
        assert needle in text, f"{needle!r} not in {text!r}"


def raw_msgpack(obj: object) -> bytes:
    """Pack without the codec, to build payloads packb would refuse to write."""
    return msgpack.packb(obj, use_bin_type=True)


def wire(dtype: object = "float32", shape: object = (2, 3), data: object = None) -> dict:
    if data is None:
        data = bytes(4 * 6)
    return {"dtype": dtype, "shape": shape, "data": data}


# --------------------------------------------------------------------------- round trips


@SETTINGS
@given(a=any_array(), b=any_array())
def test_msgpack_round_trip_keeps_dtype_shape_and_bits_when_nested(a, b):
    msg = {"depth": a, "frames": [{"labels": b}, 3, "x"], "pair": (a, None)}
    got = unpackb(packb(msg))
    assert_same_array(got["depth"], a)
    assert_same_array(got["frames"][0]["labels"], b)
    assert got["frames"][1:] == [3, "x"]
    assert_same_array(got["pair"][0], a)
    assert got["pair"][1] is None


@SETTINGS
@given(a=any_array(), b=any_array())
def test_json_round_trip_keeps_dtype_shape_and_bits_when_nested(a, b):
    msg = {"depth": a, "frames": [{"labels": b}, 3, "x"]}
    text = dumps_json(msg)
    got = loads_json(text)
    assert_same_array(got["depth"], a)
    assert_same_array(got["frames"][0]["labels"], b)
    assert_same_array(loads_json(text.encode())["depth"], a)


@SETTINGS
@given(a=any_array())
def test_top_level_array_round_trips(a):
    assert_same_array(unpackb(packb(a)), a)
    assert_same_array(loads_json(dumps_json(a)), a)
    assert_same_array(array_from_wire(array_to_wire(a)), a)
    assert_same_array(array_from_wire(array_to_wire(a, binary=False)), a)


@SETTINGS
@given(a=any_array(), step=st.integers(1, 3), transpose=st.booleans())
def test_big_endian_and_non_contiguous_arrays_round_trip(a, step, transpose):
    view = a.astype(a.dtype.newbyteorder(">"))
    if view.ndim:
        view = view[::step]
    if transpose:
        view = view.T
    assert_same_array(unpackb(packb(view)), view)
    assert_same_array(loads_json(dumps_json(view)), view)


@SETTINGS
@given(
    scalars=st.one_of(
        st.text(),
        st.booleans(),
        st.none(),
        st.binary(),
        st.integers(-(2**63), 2**64 - 1),
        st.floats(),
    )
)
def test_plain_scalars_round_trip_through_msgpack(scalars):
    got = unpackb(packb({"v": scalars}))["v"]
    if isinstance(scalars, float) and math.isnan(scalars):
        assert math.isnan(got)
    else:
        assert got == scalars and type(got) is type(scalars)


def test_wire_form_is_documented_little_endian_c_order():
    a = np.array([[1, 2], [3, 4]], dtype=">u2").T  # big-endian and not C-contiguous
    assert array_to_wire(a) == {
        "dtype": "uint16",
        "shape": [2, 2],
        "data": b"\x01\x00\x03\x00\x02\x00\x04\x00",
    }
    assert array_to_wire(a.T, binary=False) == {
        "dtype": "uint16",
        "shape": [2, 2],
        "data": "AQACAAMABAA=",
    }
    assert json.loads(dumps_json({"a": a.T})) == {
        "a": {"dtype": "uint16", "shape": [2, 2], "data": "AQACAAMABAA="}
    }


def test_zero_d_and_empty_arrays_keep_their_shape():
    for a in (np.array(7.5, np.float32), np.zeros((0, 3), np.int16), np.zeros((2, 0, 4), bool)):
        assert_same_array(unpackb(packb(a)), a)
        assert_same_array(loads_json(dumps_json(a)), a)
    assert array_to_wire(np.array(True)) == {"dtype": "bool", "shape": [], "data": b"\x01"}


def test_numpy_scalars_become_python_scalars_and_tuples_become_lists():
    msg = {
        "i": np.int16(-3),
        "u": np.uint64(2**64 - 1),
        "f": np.float32(0.5),
        "b": np.bool_(True),
        "s": np.str_("x"),
        "t": (1, (2, 3)),
    }
    for got in (unpackb(packb(msg)), loads_json(dumps_json(msg))):
        assert got == {"i": -3, "u": 2**64 - 1, "f": 0.5, "b": True, "s": "x", "t": [1, [2, 3]]}
        assert type(got["i"]) is int and type(got["b"]) is bool and type(got["f"]) is float


def test_hand_made_wire_dicts_are_checked_and_rewritten_in_the_codec_form():
    a = np.arange(6, dtype=np.int32).reshape(2, 3)
    assert_same_array(unpackb(packb({"a": array_to_wire(a, binary=False)}))["a"], a)
    assert_same_array(loads_json(dumps_json({"a": array_to_wire(a)}))["a"], a)
    with pytest.raises(CodecError) as exc:
        packb({"a": {"dtype": "int32", "shape": [2, 3], "data": b"short"}})
    assert_message(exc, "a: data has 5 bytes", "needs 24")


# --------------------------------------------------------------------------- zero copy


def test_unpackb_arrays_view_the_bytes_decoded_from_the_payload():
    a = np.arange(12, dtype=np.float64).reshape(3, 4)
    got = unpackb(packb({"depth": a}))["depth"]
    assert not got.flags.owndata
    assert not got.flags.writeable  # documented: decoded arrays are read-only
    base = got
    while isinstance(base, np.ndarray):
        base = base.base
    assert type(base) is bytes and len(base) == a.nbytes
    assert np.shares_memory(got, np.frombuffer(base, dtype=np.uint8))


def test_array_from_wire_does_not_copy_the_data():
    data = np.arange(6, dtype="<i4").tobytes()
    got = array_from_wire({"dtype": "int32", "shape": [2, 3], "data": data})
    assert got.base.base is data
    assert np.shares_memory(got, np.frombuffer(data, dtype=np.uint8))
    with pytest.raises(ValueError):
        got[0, 0] = 1


# --------------------------------------------------------------------------- malformed arrays


@pytest.mark.parametrize(
    ("obj", "needles"),
    [
        (wire(data=bytes(10)), ["depth: data has 10 bytes but shape [2, 3] of float32 needs 24"]),
        (wire(data=bytes(30)), ["data has 30 bytes", "needs 24"]),
        (wire(dtype="complex64"), ["depth: dtype 'complex64' is not allowed", "float64"]),
        (wire(dtype="float32 "), ["dtype 'float32 ' is not allowed", "uint8"]),
        (wire(dtype=7), ["dtype 7 is not allowed", "allowed: bool, uint8"]),
        (wire(dtype="<f4"), ["dtype '<f4' is not allowed"]),
        (wire(shape=[2, -3]), ["depth: shape[1] is -3", "non-negative ints"]),
        (wire(shape=[2.0, 3]), ["shape[0] is 2.0", "non-negative ints"]),
        (wire(shape=[True, 3]), ["shape[0] is True", "non-negative ints"]),
        (wire(shape=["2", 3]), ["shape[0] is '2'"]),
        (wire(shape=6), ["shape must be a list of non-negative ints, got int"]),
        (wire(shape=[1] * 9, data=bytes(4)), ["shape has 9 dimensions", "at most 8"]),
        (wire(shape=[2**62, 2**62]), ["too large", "2**63"]),
        (wire(shape=[0, 2**63], data=b""), ["too large"]),
        (wire(data=[0] * 24), ["data must be", "got list"]),
        (wire(data=bytearray(24)), ["data must be", "got bytearray"]),
        ({"dtype": "uint8", "shape": [1]}, ["exactly the keys dtype, shape, data", "missing data"]),
        ({**wire(), "order": "C"}, ["exactly the keys", "unexpected order"]),
        ([1, 2], ["must be a map", "got list"]),
    ],
)
def test_array_from_wire_rejects_malformed_arrays_naming_field_and_rule(obj, needles):
    with pytest.raises(CodecError) as exc:
        array_from_wire(obj, field="depth")
    assert_message(exc, *needles)


@pytest.mark.parametrize(
    ("data", "needles"),
    [
        ("AAAA!AAA", ["not valid base64", "standard alphabet"]),
        ("AAAAAAA", ["not valid base64"]),  # missing padding
        ("AAAA AAA", ["not valid base64"]),  # whitespace
        ("__--", ["not valid base64"]),  # URL-safe alphabet
        ("AAAA\u00e9AAA", ["not valid base64"]),  # non-ASCII
        ("AAAA", ["data has 3 bytes after base64 decoding", "needs 24"]),
    ],
)
def test_bad_base64_is_rejected_naming_the_field(data, needles):
    with pytest.raises(CodecError) as exc:
        loads_json(json.dumps({"frame": {"depth": wire(data=data)}}))
    assert_message(exc, "frame.depth: ", *needles)


def test_malformed_array_errors_name_the_path_inside_the_message():
    bad = wire(data=b"\x00")
    payload = raw_msgpack({"frames": [{}, {}, {"labels": bad}]})
    with pytest.raises(CodecError) as exc:
        unpackb(payload)
    assert_message(exc, "frames[2].labels: data has 1 bytes but shape [2, 3] of float32 needs 24")
    with pytest.raises(CodecError) as exc:
        unpackb(raw_msgpack({"odd key": [wire(dtype="object")]}))
    assert_message(exc, "[\"odd key\"][0]: dtype 'object' is not allowed")
    with pytest.raises(CodecError) as exc:
        unpackb(raw_msgpack(wire(dtype="str")))
    assert_message(exc, "payload: dtype 'str' is not allowed")


def test_only_maps_with_exactly_the_three_keys_are_arrays():
    for not_array in (
        {"dtype": "uint8", "shape": [1]},
        {"dtype": "uint8", "shape": [1], "data": b"\x00", "unit": "m"},
        {"data": b"\x00"},
    ):
        assert unpackb(raw_msgpack({"x": not_array})) == {"x": not_array}
        assert unpackb(packb({"x": not_array})) == {"x": not_array}
        text = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in not_array.items()}
        assert loads_json(json.dumps({"x": text})) == {"x": text}


def test_each_codec_insists_on_its_own_data_form():
    as_text = wire(data=base64.b64encode(bytes(24)).decode())
    with pytest.raises(CodecError) as exc:
        unpackb(raw_msgpack({"depth": as_text}))
    assert_message(exc, "depth: data must be bytes (a msgpack bin), got str")


# --------------------------------------------------------------------------- encoding errors


@pytest.mark.parametrize(
    "a",
    [
        np.zeros(3, dtype=object),
        np.zeros(3, dtype=np.complex64),
        np.array(["a", "b"]),
        np.array([b"a"]),
        np.zeros(2, dtype="datetime64[s]"),
        np.zeros(2, dtype=[("x", "f4"), ("y", "f4")]),
        np.zeros(2, dtype=np.longdouble)
        if np.dtype(np.longdouble).itemsize > 8
        else np.zeros(2, dtype=np.timedelta64),
    ],
    ids=lambda a: a.dtype.str,
)
def test_encoding_an_unsupported_dtype_names_it_and_the_allowed_list(a):
    for encode in (packb, dumps_json):
        with pytest.raises(CodecError) as exc:
            encode({"frame": {"depth": a}})
        assert_message(
            exc,
            "frame.depth: dtype",
            a.dtype.name,
            "not allowed",
            "allowed: " + ", ".join(ALLOWED_DTYPES),
        )
    with pytest.raises(CodecError):
        array_to_wire(a)


@pytest.mark.parametrize(
    ("obj", "needles"),
    [
        ({"a": {1, 2}}, ["a: cannot encode set", "allowed: dict with str keys"]),
        ({"a": [object()]}, ["a[0]: cannot encode object"]),
        ({"a": 1j}, ["cannot encode complex"]),
        ({"a": np.complex64(1)}, ["cannot encode complex64"]),
        ({"a": {3: "x"}}, ["a: map key 3 is a int", "map keys must be str"]),
        ({"a": 2**64}, ["a: integer 18446744073709551616 is out of range"]),
        ({"a": -(2**63) - 1}, ["out of range"]),
        ({"a": np.zeros((1,) * 9)}, ["a: array has 9 dimensions", "at most 8"]),
        ({"a": "\ud800"}, ["cannot encode as msgpack"]),
    ],
)
def test_packb_rejects_what_the_wire_cannot_carry(obj, needles):
    with pytest.raises(CodecError) as exc:
        packb(obj)
    assert_message(exc, *needles)


def test_json_rejects_non_finite_floats_and_bytes_outside_arrays():
    for value in (math.nan, math.inf, -math.inf, np.float32("nan")):
        with pytest.raises(CodecError) as exc:
            dumps_json({"pose": [0.0, value]})
        assert_message(exc, "pose[1]: ", "cannot be written to JSON", "finite floats")
        assert math.isnan(unpackb(packb(value))) or math.isinf(unpackb(packb(value)))
    with pytest.raises(CodecError) as exc:
        dumps_json({"blob": b"\x00"})
    assert_message(exc, "blob: bytes cannot be written to JSON", "uint8 array")
    nan_array = np.array([np.nan, np.inf], np.float32)
    assert_same_array(loads_json(dumps_json(nan_array)), nan_array)


def test_self_containing_and_too_deep_trees_are_rejected():
    loop: list = []
    loop.append(loop)
    deep: list = []
    for _ in range(MAX_DEPTH + 1):
        deep = [deep]
    for encode in (packb, dumps_json):
        for obj in (loop, deep):
            with pytest.raises(CodecError) as exc:
                encode(obj)
            assert_message(exc, f"nested deeper than {MAX_DEPTH} levels")


# --------------------------------------------------------------------------- malformed payloads


def test_non_string_map_keys_and_ext_types_are_rejected():
    with pytest.raises(CodecError) as exc:
        unpackb(raw_msgpack({1: 2}))
    assert_message(exc, "map keys must be str")
    with pytest.raises(CodecError) as exc:
        unpackb(raw_msgpack({"a": {b"k": 2}}))
    assert_message(exc, "a: map key b'k' is a bytes", "map keys must be str")
    with pytest.raises(CodecError) as exc:
        unpackb(raw_msgpack({"t": [msgpack.ExtType(5, b"x")]}))
    assert_message(exc, "t[0]: ExtType values are not allowed", "allowed: map, list")
    with pytest.raises(CodecError) as exc:
        unpackb(raw_msgpack({"stamp": msgpack.Timestamp(1, 0)}))
    assert_message(exc, "stamp: Timestamp values are not allowed")


def test_truncated_msgpack_is_a_codec_error_at_every_cut():
    msg = {
        "frames": [
            {
                "depth": np.arange(20, dtype=np.float32).reshape(4, 5),
                "labels": np.arange(20, dtype=np.uint16),
                "id": "f-1",
                "t": 1.5,
            }
        ],
        "n": 2**40,
        "ok": True,
        "none": None,
        "blob": b"\x01\x02",
    }
    payload = packb(msg)
    for cut in range(len(payload)):
        try:
            unpackb(payload[:cut])
        except CodecError as exc:
            assert str(exc)
    with pytest.raises(CodecError) as exc:
        unpackb(payload[:-1])
    assert_message(exc, "payload is not valid msgpack")
    with pytest.raises(CodecError) as exc:
        unpackb(payload + b"\x00")
    assert_message(exc, "payload is not valid msgpack")


def test_truncated_json_is_a_codec_error_at_every_cut():
    text = dumps_json({"frames": [{"depth": np.arange(6, dtype=np.float32), "id": "x"}]})
    for cut in range(len(text)):
        try:
            loads_json(text[:cut])
        except CodecError as exc:
            assert str(exc)


@settings(max_examples=1000, deadline=None)
@given(data=st.binary(max_size=200))
def test_garbage_bytes_give_a_codec_error_or_a_value(data):
    for decode in (unpackb, loads_json):
        try:
            decode(data)
        except CodecError:
            pass


@settings(max_examples=500, deadline=None)
@given(text=st.text(alphabet='{}[]":,0123456789.eE-+ tfnaulrsdhpy', max_size=80))
def test_garbage_json_text_gives_a_codec_error_or_a_value(text):
    try:
        loads_json(text)
    except CodecError:
        pass


@pytest.mark.parametrize(
    "payload",
    [
        b"\xdd\xff\xff\xff\xff",
        b"\xdf\xff\xff\xff\xff",
        b"\xc6\xff\xff\xff\xff",
        b"\xdb\xff\xff\xff\xff",
        b"\xc9\xff\xff\xff\xff\x05",
        b"\x91" * 2000,
        b"\xc1",
    ],
    ids=["array32", "map32", "bin32", "str32", "ext32", "deep", "reserved"],
)
def test_hostile_length_headers_and_nesting_are_codec_errors(payload):
    with pytest.raises(CodecError) as exc:
        unpackb(payload)
    assert_message(exc, "payload is not valid msgpack")


def test_length_headers_cannot_make_the_decoder_allocate_more_than_the_payload():
    # Each header claims 2**20 elements or bytes in a payload of a few bytes.
    for payload in (
        b"\xdd\x00\x10\x00\x00",
        b"\xdf\x00\x10\x00\x00",
        b"\xc6\x00\x10\x00\x00",
        b"\xdb\x00\x10\x00\x00",
    ):
        tracemalloc.start()
        try:
            with pytest.raises(CodecError):
                unpackb(payload)
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert peak < 2**18, f"{payload!r} made the decoder allocate {peak} bytes"


def test_json_constants_huge_numbers_and_deep_nesting_are_codec_errors():
    for text, needle in [
        ('{"a": NaN}', "NaN is not allowed"),
        ("[Infinity]", "Infinity is not allowed"),
        ("[1e400]", "1e400 overflows float64"),
        ("[18446744073709551616]", "[0]: integer 18446744073709551616"),
        ("9" * 5000, "not valid JSON"),
        ("[" * 100_000, "not valid JSON"),
        ("[" * 300 + "]" * 300, f"nested deeper than {MAX_DEPTH}"),
        (b"\xff\xfe\x00", "not valid JSON"),
        ("{'a': 1}", "not valid JSON"),
    ]:
        with pytest.raises(CodecError) as exc:
            loads_json(text)
        assert_message(exc, needle)


def test_payloads_over_max_bytes_are_refused_before_decoding():
    payload = packb({"depth": np.zeros(100, np.float32)})
    assert unpackb(payload, max_bytes=len(payload))["depth"].shape == (100,)
    with pytest.raises(CodecError) as exc:
        unpackb(payload, max_bytes=len(payload) - 1)
    assert_message(exc, f"payload has {len(payload)} bytes", f"max_bytes={len(payload) - 1}")
    with pytest.raises(CodecError):
        unpackb(b"\xc1" * 100, max_bytes=10)  # refused on size, not parsed
    text = dumps_json({"name": "é" * 10})
    n = len(text.encode())
    assert loads_json(text, max_bytes=n) == {"name": "é" * 10}
    with pytest.raises(CodecError) as exc:
        loads_json(text, max_bytes=n - 1)
    assert_message(exc, f"payload has {n} bytes")
    assert DEFAULT_MAX_BYTES == 256 * 2**20


def test_non_bytes_payloads_are_codec_errors():
    with pytest.raises(CodecError) as exc:
        unpackb("not bytes")
    assert_message(exc, "payload must be bytes, got str")
    with pytest.raises(CodecError) as exc:
        loads_json(3)
    assert_message(exc, "payload must be str or bytes, got int")
    assert unpackb(memoryview(packb([1]))) == [1]


# --------------------------------------------------------------------------- element limits
TREES = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=5),
    lambda children: (
        st.lists(children, max_size=6) | st.dictionaries(st.text(max_size=4), children, max_size=5)
    ),
    max_leaves=40,
)


def elements(tree) -> int:
    """The codec's definition: every value, map key and container is one element."""
    if isinstance(tree, dict):
        return 1 + sum(1 + elements(v) for v in tree.values())
    if isinstance(tree, list):
        return 1 + sum(elements(v) for v in tree)
    return 1


def peak_bytes(fn) -> int:
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


@SETTINGS
@given(TREES, st.integers(1, 60))
def test_msgpack_is_refused_exactly_when_it_has_more_elements_than_allowed(tree, max_elements):
    payload = packb(tree)
    if elements(tree) <= max_elements:
        assert unpackb(payload, max_elements=max_elements) == tree
    else:
        with pytest.raises(LimitError) as exc:
            unpackb(payload, max_elements=max_elements)
        assert exc.value.limit == "max_elements" and exc.value.found > max_elements
        assert_message(
            exc, f"at most max_elements={max_elements}", "send long lists of numbers as arrays"
        )


@SETTINGS
@given(TREES, st.integers(1, 60))
def test_json_over_the_element_limit_is_refused_counted_exactly_without_marks_in_strings(
    tree, max_elements
):
    text = dumps_json(tree)
    exact = not any(mark in string for string in _strings(tree) for mark in ",:[{")
    try:
        decoded = loads_json(text, max_elements=max_elements)
    except LimitError as exc:
        assert exc.limit == "max_elements"
        # the bound never refuses a tree it counts exactly
        assert not exact or elements(tree) > max_elements
    else:
        assert elements(tree) <= max_elements  # never lets more through
        assert decoded == json.loads(text)


def _strings(tree):
    if isinstance(tree, dict):
        for key, value in tree.items():
            yield key
            yield from _strings(value)
    elif isinstance(tree, list):
        for value in tree:
            yield from _strings(value)
    elif isinstance(tree, str):
        yield tree


def test_arrays_count_as_a_few_elements_whatever_their_size():
    payload = {"depth": np.zeros((480, 640), np.float32), "labels": np.zeros((480, 640), np.uint16)}
    assert unpackb(packb(payload), max_elements=30)["depth"].shape == (480, 640)
    assert loads_json(dumps_json(payload), max_elements=30)["labels"].shape == (480, 640)
    with pytest.raises(LimitError):
        unpackb(packb(payload), max_elements=10)


@pytest.mark.parametrize("form", ["msgpack", "json"])
def test_a_body_of_empty_lists_is_refused_before_anything_is_built(form):
    # The hostile review's body: 16 MiB of empty lists, 1.4 GB and 94 s in the server before.
    n = 2**24 - 5
    payload = (
        (b"\xdd" + n.to_bytes(4, "big") + b"\x90" * n)
        if form == "msgpack"
        else b"[" + b"[]," * (n // 3) + b"[]]"
    )
    decode = unpackb if form == "msgpack" else loads_json
    with pytest.raises(LimitError) as exc:
        decode(payload, max_elements=100_000)
    assert exc.value.found > 100_000
    peak = peak_bytes(lambda: pytest.raises(LimitError, decode, payload, max_elements=100_000))
    assert peak < 2**20, f"refusing it allocated {peak} bytes"


def test_malformed_msgpack_stops_the_count_and_is_reported_by_msgpack():
    for payload, needle in [
        (b"\x92\xc1\x01", "reserved type byte 0xc1"),  # the count stops at 0xc1
        # what follows the object is not counted
        (b"\x01" + b"\x90" * 20, "not valid msgpack"),
    ]:
        with pytest.raises(CodecError) as exc:
            unpackb(payload, max_elements=2)
        assert not isinstance(exc.value, LimitError)
        assert_message(exc, needle)


def test_the_size_limit_is_a_limit_error_naming_max_bytes():
    with pytest.raises(LimitError) as exc:
        unpackb(bytes(100), max_bytes=10)
    assert (exc.value.limit, exc.value.allowed, exc.value.found) == ("max_bytes", 10, 100)


def test_every_legitimate_payload_of_tcsm_passes_the_servers_element_limit_with_room():
    import store_child

    from tcsm.server.settings import ServerSettings

    limit = ServerSettings.model_fields["max_body_elements"].default
    frame = store_child.stream_frame(0)
    line = [[0.1 * i, 0.2, 0.3] for i in range(1000)]
    payloads = {
        "frame": frame.to_wire(),
        "frame in JSON": frame.to_wire(binary=False),
        "1000 x 1000 line of sight as lists": {
            "form": "pairwise",
            "origins": line,
            "targets": line,
        },
        "100000 viewshed targets as lists (the model's most)": {
            "form": "viewshed",
            "range_m": 3.0,
            "targets": [[0.01 * i, 0.5] for i in range(100_000)],
        },
        "10000 label names": {"names": [f"class-{i}" for i in range(10_000)]},
    }
    for name, tree in payloads.items():
        for encode, decode in ((packb, unpackb), (dumps_json, loads_json)):
            if name == "frame in JSON" and encode is packb:
                continue
            payload = encode(tree)
            decode(payload, max_elements=limit // 2)  # room to spare: half the limit is enough
    assert elements(payloads["1000 x 1000 line of sight as lists"]) < limit // 100


FINITE = st.floats(allow_nan=False, allow_infinity=False)


@SETTINGS
@given(
    st.lists(
        st.tuples(
            st.integers(0, 2**40),
            st.text(max_size=12),
            st.lists(FINITE, min_size=3, max_size=3),
            st.floats(0, 1),
            st.lists(st.text(max_size=8), max_size=3),
        ),
        max_size=8,
    )
)
def test_a_model_answer_encodes_to_what_its_dump_encodes_to(rows):
    """The fast path of answers (pydantic's and msgpack's encoders) against the tree walk."""
    from tcsm.schemas import api

    model = api.ObjectsPublic(
        seq=len(rows),
        objects=[
            api.ObjectPublic(
                object_id=i,
                label=i % 7,
                label_name=name,
                centroid_W=xyz,
                bbox_min_W=xyz,
                bbox_max_W=xyz,
                mean_confidence=c,
                max_confidence=c,
                voxels=3,
                first_seen_seq=1,
                last_seen_seq=i,
                agents=agents,
            )
            for i, name, xyz, c, agents in rows
        ],
    )
    tree = model.model_dump(mode="json")
    assert encode_answer(model, as_msgpack=True) == packb(tree)
    assert json.loads(encode_answer(model, as_msgpack=False)) == json.loads(dumps_json(tree))
    assert loads_json(encode_answer(model, as_msgpack=False)) == tree
