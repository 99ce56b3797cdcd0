"""Array transport: nested JSON lists, base64 little-endian buffers, and the safetensors binary
format (https://huggingface.co/docs/safetensors: 8-byte little-endian header length, a JSON header
of {name: {dtype, shape, data_offsets}} plus "__metadata__", then the raw buffers). safetensors is
a standard that carries no code, so parsing it is safe; it is implemented here with numpy alone so
the service needs no extra package. Every decoder raises TensorError naming the field. The
writers live in the client SDK (vadv2_client.codec): each side owns one direction."""

from __future__ import annotations

import base64
import binascii
import json
import struct

import numpy as np

# safetensors dtype names <-> numpy, little-endian
DTYPES = {
    "F32": "<f4",
    "F64": "<f8",
    "F16": "<f2",
    "I64": "<i8",
    "I32": "<i4",
    "I16": "<i2",
    "I8": "i1",
    "U8": "u1",
    "BOOL": "?",
}
JSON_DTYPES = {
    "float32": "<f4",
    "float64": "<f8",
    "float16": "<f2",
    "int64": "<i8",
    "int32": "<i4",
    "uint8": "u1",
    "bool": "?",
}
MAX_HEADER_BYTES = 1 << 20


class TensorError(ValueError):
    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


def from_json_value(field: str, value, dtype: str, max_elements: int) -> np.ndarray:
    """A nested list, or {"b64": ..., "shape": [...], "dtype": ...} -> ndarray of `dtype`."""
    if isinstance(value, dict):
        return from_base64(field, value, max_elements)
    try:
        arr = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError):
        raise TensorError(field, f"expected a rectangular nested list of {dtype} numbers") from None
    if arr.dtype == object or arr.size > max_elements:
        raise TensorError(
            field, f"expected a rectangular nested list of at most {max_elements} {dtype} numbers"
        )
    return arr


def from_base64(field: str, value: dict, max_elements: int) -> np.ndarray:
    keys = set(value)
    if keys != {"b64", "shape", "dtype"}:
        raise TensorError(
            field, f"a base64 tensor needs exactly the keys b64, shape, dtype; got {sorted(keys)}"
        )
    dtype = JSON_DTYPES.get(value["dtype"])
    if dtype is None:
        raise TensorError(
            field, f"dtype {value['dtype']!r} not supported; expected one of {sorted(JSON_DTYPES)}"
        )
    shape = value["shape"]
    if not isinstance(shape, list) or not all(isinstance(d, int) and d >= 0 for d in shape):
        raise TensorError(field, "shape must be a list of non-negative integers")
    count = int(np.prod(shape)) if shape else 1
    if count > max_elements:
        raise TensorError(field, f"{count} elements exceed the limit of {max_elements}")
    try:
        raw = base64.b64decode(value["b64"], validate=True)
    except (binascii.Error, TypeError, ValueError):
        raise TensorError(field, "b64 is not valid base64") from None
    if len(raw) != count * np.dtype(dtype).itemsize:
        raise TensorError(
            field,
            f"{len(raw)} bytes do not match shape {shape} of {value['dtype']} ({count * np.dtype(dtype).itemsize} bytes)",
        )
    return np.frombuffer(raw, dtype=dtype).reshape(shape)


def read_safetensors(body: bytes, max_elements: int) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Parse a safetensors buffer -> (tensors, metadata), validating every offset."""
    if len(body) < 8:
        raise TensorError("body", "too short for a safetensors buffer (needs an 8-byte header length)")
    (header_len,) = struct.unpack("<Q", body[:8])
    if header_len > MAX_HEADER_BYTES or 8 + header_len > len(body):
        raise TensorError(
            "body", f"safetensors header length {header_len} is invalid for a {len(body)}-byte body"
        )
    try:
        header = json.loads(body[8 : 8 + header_len])
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise TensorError("body", "safetensors header is not valid JSON") from None
    if not isinstance(header, dict):
        raise TensorError("body", "safetensors header must be a JSON object")
    metadata = header.pop("__metadata__", {}) or {}
    if not isinstance(metadata, dict) or not all(isinstance(v, str) for v in metadata.values()):
        raise TensorError("body", "__metadata__ must map strings to strings")
    data = memoryview(body)[8 + header_len :]
    tensors, total = {}, 0
    for name, info in header.items():
        try:
            dtype = DTYPES[info["dtype"]]
            shape = [int(d) for d in info["shape"]]
            start, end = (int(o) for o in info["data_offsets"])
        except (KeyError, TypeError, ValueError):
            raise TensorError(
                name, f"safetensors entry needs dtype (one of {sorted(DTYPES)}), shape and data_offsets"
            ) from None
        count = int(np.prod(shape)) if shape else 1
        total += count
        if min(shape, default=0) < 0 or total > max_elements:
            raise TensorError(
                name, f"shape {shape} is negative or exceeds the limit of {max_elements} elements"
            )
        if not 0 <= start <= end <= len(data) or end - start != count * np.dtype(dtype).itemsize:
            raise TensorError(
                name, f"data_offsets [{start}, {end}] do not fit shape {shape} of {info['dtype']} in the body"
            )
        tensors[name] = np.frombuffer(data[start:end], dtype=dtype).reshape(shape)
    return tensors, metadata
