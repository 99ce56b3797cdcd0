"""The array decoders in service/tensors.py, on small real artifacts: JSON lists, base64 tensors
written by the client SDK, safetensors bodies written by the SDK and by the `safetensors` package,
and PNG/JPEG/GIF frames written by Pillow. Every refusal must be an InputError naming the field and
the expected form, since that is what the client's 422 carries."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
import safetensors.numpy
from vadv2_client.codec import to_base64, write_safetensors

from vadv2.contract.features import InputError
from vadv2.service.tensors import element_count, from_json_value, read_safetensors

BIG = 1 << 20


def check(excinfo, field: str, fragment: str) -> None:
    """The raised InputError names `field`, its message contains `fragment`, and it is a 422."""
    err = excinfo.value
    assert err.field == field, err
    assert fragment in err.message, err.message
    assert (err.status, err.type) == (422, "validation_error")


# ------------------------------------------------------------------------------ element_count


def test_element_count_uses_exact_integers():
    assert element_count("x", [2, 3, 4], BIG) == 24
    assert element_count("x", [], BIG) == 1  # a scalar
    assert element_count("x", [5, 0], BIG) == 0
    # 2**62 * 4 * 256 wraps to 0 in int64; the exact product is refused.
    with pytest.raises(InputError) as e:
        element_count("x", [2**62, 4, 256], BIG)
    check(e, "x", f"holds {2**72} elements, over the limit of {BIG}")


@pytest.mark.parametrize("shape", [[-1], [2, -3], [1.0], [True, 2], "3", None, [1] * 9, [[2]]])
def test_element_count_refuses_malformed_shapes(shape):
    with pytest.raises(InputError) as e:
        element_count("t", shape, BIG)
    check(e, "t", "shape must be a list of at most 8 non-negative integers")


# ---------------------------------------------------------------------------- nested JSON lists


def test_nested_list_becomes_an_array_of_the_asked_dtype():
    arr = from_json_value("t", [[1, 2.5], [3, 4]], "float32", BIG)
    assert arr.dtype == np.float32 and arr.shape == (2, 2)
    np.testing.assert_array_equal(arr, [[1, 2.5], [3, 4]])
    assert from_json_value("m", [True, False], "bool", BIG).dtype == np.bool_


@pytest.mark.parametrize(
    "value, dtype",
    [
        ([[1, 2], [3]], "float32"),  # ragged
        ([300], "uint8"),  # out of range: numpy raises OverflowError
        ([-1], "uint8"),
        ([10**400], "float32"),  # a 400-digit integer does not fit a float
        ([["a"]], "float32"),
        ([{"x": 1}], "float32"),
    ],
)
def test_nested_list_refusals_name_the_expected_form(value, dtype):
    with pytest.raises(InputError) as e:
        from_json_value("scene.map.tokens", value, dtype, BIG)
    check(e, "scene.map.tokens", f"expected a rectangular nested list of {dtype} numbers")


def test_nested_list_over_max_elements():
    with pytest.raises(InputError) as e:
        from_json_value("t", [[0.0] * 3] * 2, "float32", 5)
    check(e, "t", "at most 5 float32 numbers")
    assert from_json_value("t", [[0.0] * 5], "float32", 5).shape == (1, 5)  # the limit itself passes


# ------------------------------------------------------------------------------- base64 tensors


@pytest.mark.parametrize(
    "arr",
    [
        np.arange(12, dtype=np.float32).reshape(3, 4),
        np.arange(6, dtype=np.float16).reshape(2, 3),
        np.arange(5, dtype=np.float64),
        np.array([[0, 255], [7, 9]], np.uint8),
        np.array([True, False, True]),
        np.arange(4, dtype=np.int64),
        np.arange(8, dtype=">f4").reshape(2, 4),  # big-endian: the SDK sends it little-endian
        np.arange(20, dtype=np.float32).reshape(4, 5)[:, 1:3],  # not contiguous
        np.zeros((0, 3), np.float32),  # empty, b64 ""
    ],
)
def test_base64_round_trip_through_the_sdk_codec(arr):
    out = from_json_value("t", to_base64(arr), "float32", BIG)
    assert out.shape == arr.shape and out.dtype == arr.dtype.newbyteorder("<")
    np.testing.assert_array_equal(out, arr)


def b64_tensor(**changes):
    value = to_base64(np.arange(6, dtype=np.float32).reshape(2, 3))
    value.update(changes)
    return value


@pytest.mark.parametrize(
    "value, fragment",
    [
        ({"b64": "", "shape": [0]}, "exactly the keys b64, shape, dtype; got ['b64', 'shape']"),
        (b64_tensor(extra=1), "exactly the keys b64, shape, dtype; got ['b64', 'dtype', 'extra', 'shape']"),
        (b64_tensor(dtype="float128"), "dtype must be one of ['bool', 'float16', 'float32'"),
        (b64_tensor(dtype="F32"), "dtype must be one of"),  # the safetensors name is not the JSON one
        (
            b64_tensor(dtype=["float32"]),
            "dtype must be one of",
        ),  # unhashable: no TypeError from a dict lookup
        (b64_tensor(dtype={"float32": 1}), "dtype must be one of"),
        (b64_tensor(dtype=None), "dtype must be one of"),
        (b64_tensor(shape=[2, -3]), "shape must be a list of at most 8 non-negative integers"),
        (b64_tensor(shape="2,3"), "shape must be a list"),
        (b64_tensor(shape=[2**62, 4, 256], b64=""), "over the limit of"),
        (b64_tensor(shape=[4294967296, 4294967296], b64=""), "18446744073709551616 elements, over the limit"),
        (b64_tensor(b64=12), "b64 must be a base64 string"),
        (b64_tensor(b64="not base64!"), "b64 is not valid base64"),
        (b64_tensor(b64="QUJ"), "b64 is not valid base64"),  # missing padding
        (b64_tensor(shape=[2, 2]), "24 bytes do not match shape [2, 2] of float32 (16 bytes)"),
        (b64_tensor(shape=[2, 4]), "24 bytes do not match shape [2, 4] of float32 (32 bytes)"),
    ],
)
def test_base64_refusals_name_the_expected_form(value, fragment):
    with pytest.raises(InputError) as e:
        from_json_value("candidates", value, "float32", BIG)
    check(e, "candidates", fragment)


def test_base64_over_max_elements_is_refused_before_decoding():
    with pytest.raises(InputError) as e:
        from_json_value("t", b64_tensor(), "float32", 5)
    check(e, "t", "shape [2, 3] holds 6 elements, over the limit of 5")


# ---------------------------------------------------------------------------------- safetensors

NAMES = {"map_tokens", "map_mask", "navi"}


def sample_tensors():
    return {
        "map_tokens": np.arange(8, dtype=np.float32).reshape(2, 4),
        "map_mask": np.array([True, False]),
        "navi": np.eye(6, dtype=np.float32)[1],
    }


def hand_made(header: dict | bytes, data: bytes = b"") -> bytes:
    """A safetensors body by hand: 8-byte little-endian header length, JSON header, data."""
    head = header if isinstance(header, bytes) else json.dumps(header).encode()
    return struct.pack("<Q", len(head)) + head + data


@pytest.mark.parametrize(
    "write",
    [
        lambda t, m: write_safetensors(t, m),
        lambda t, m: safetensors.numpy.save(t, metadata=m),
    ],
    ids=["vadv2_client", "safetensors_package"],
)
def test_safetensors_bodies_from_both_writers(write):
    tensors = sample_tensors()
    meta = {"top_k": "3", "request_id": "abc"}
    out, metadata = read_safetensors(write(tensors, meta), NAMES, BIG)
    assert metadata == meta
    assert set(out) == set(tensors)
    for name, arr in tensors.items():
        assert out[name].dtype == arr.dtype and out[name].shape == arr.shape
        np.testing.assert_array_equal(out[name], arr)


def test_safetensors_without_metadata_reads_empty_metadata():
    out, metadata = read_safetensors(write_safetensors({"navi": np.zeros(6, np.float32)}), NAMES, BIG)
    assert metadata == {} and out["navi"].shape == (6,)


def test_unknown_tensor_names_are_refused_naming_the_first():
    body = write_safetensors(
        {**sample_tensors(), "zeta": np.zeros(1, np.float32), "alpha": np.zeros(1, np.float32)}
    )
    with pytest.raises(InputError) as e:
        read_safetensors(body, NAMES, BIG)
    check(
        e,
        "alpha",
        "unknown tensors ['alpha', 'zeta']; expected names from ['map_mask', 'map_tokens', 'navi']",
    )


def test_unsupported_dtype_is_refused_naming_the_tensor():
    body = safetensors.numpy.save({"navi": np.zeros(6, np.uint16)})
    with pytest.raises(InputError) as e:
        read_safetensors(body, NAMES, BIG)
    check(e, "navi", "dtype U16 not supported; expected one of ['BOOL', 'F16', 'F32'")


def test_element_limit_counts_all_tensors_together():
    tensors = {"map_tokens": np.zeros((2, 4), np.float32), "navi": np.zeros(6, np.float32)}
    body = write_safetensors(tensors)
    read_safetensors(body, NAMES, 14)  # 8 + 6 fits exactly
    with pytest.raises(InputError) as e:
        read_safetensors(body, NAMES, 13)
    # safetensors.deserialize returns tensors in hash-map order, so either may be the one that
    # crosses the limit.
    assert e.value.field in tensors
    assert e.value.message == "the tensors hold more than 13 elements in all"
    with pytest.raises(InputError) as e:
        read_safetensors(body, NAMES, 7)
    check(e, "map_tokens", "shape [2, 4] holds 8 elements, over the limit of 7")


F32x2 = {"dtype": "F32", "shape": [2]}


@pytest.mark.parametrize(
    "body",
    [
        # overlapping data offsets: b starts inside a
        hand_made(
            {"map_tokens": {**F32x2, "data_offsets": [0, 8]}, "navi": {**F32x2, "data_offsets": [4, 12]}},
            bytes(12),
        ),
        # two tensors on the same bytes
        hand_made(
            {"map_tokens": {**F32x2, "data_offsets": [0, 8]}, "navi": {**F32x2, "data_offsets": [0, 8]}},
            bytes(8),
        ),
        # a gap between tensors, and bytes after the last one
        hand_made(
            {"map_tokens": {**F32x2, "data_offsets": [0, 8]}, "navi": {**F32x2, "data_offsets": [12, 20]}},
            bytes(20),
        ),
        hand_made({"navi": {**F32x2, "data_offsets": [0, 8]}}, bytes(12)),
        # offsets that disagree with the shape
        hand_made({"navi": {**F32x2, "data_offsets": [0, 4]}}, bytes(4)),
        # shape products that overflow 64 bits, with an empty buffer
        hand_made({"navi": {"dtype": "F32", "shape": [4294967296, 4294967296], "data_offsets": [0, 0]}}),
        hand_made({"navi": {"dtype": "F32", "shape": [2**62, 4, 256], "data_offsets": [0, 0]}}),
        # a header nested 10,000 deep (a recursive JSON parser would blow its stack)
        hand_made(('{"navi":' + "[" * 10_000 + "]" * 10_000 + "}").encode()),
        # metadata must map strings to strings
        hand_made({"__metadata__": {"top_k": 3}}),
        hand_made(b"{not json"),
        # header length beyond the body, and absurdly large
        struct.pack("<Q", 1000) + b"{}",
        struct.pack("<Q", 2**63) + b"{}",
        b"",
        b"\x02\x00\x00",
    ],
    ids=[
        "overlap",
        "same-bytes",
        "gap",
        "trailing-bytes",
        "offsets-vs-shape",
        "overflow-2x2**32",
        "overflow-2**62",
        "nested-10000",
        "metadata-not-string",
        "header-not-json",
        "header-length-past-body",
        "header-length-huge",
        "empty",
        "shorter-than-length-field",
    ],
)
def test_malformed_safetensors_bodies_are_refused_as_body(body):
    with pytest.raises(InputError) as e:
        read_safetensors(body, NAMES, BIG)
    check(e, "body", "not a valid safetensors buffer")


@pytest.mark.parametrize("cut", [1, 4, 9])
def test_truncated_safetensors_bodies_are_refused(cut):
    body = write_safetensors(sample_tensors(), {"top_k": "3"})
    with pytest.raises(InputError) as e:
        read_safetensors(body[:-cut], NAMES, BIG)
    check(e, "body", "not a valid safetensors buffer")
    with pytest.raises(InputError) as e:  # and cut inside the header
        read_safetensors(body[: 8 + cut], NAMES, BIG)
    check(e, "body", "not a valid safetensors buffer")
