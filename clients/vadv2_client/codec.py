"""Request encoding: base64 arrays for JSON and the safetensors binary body (the service's
compact format: 8-byte little-endian header length, JSON header, raw little-endian buffers)."""

from __future__ import annotations

import base64
import json
import struct

import numpy as np

SAFETENSORS_TYPES = {
    np.dtype("<f4"): "F32",
    np.dtype("<f8"): "F64",
    np.dtype("<f2"): "F16",
    np.dtype("<i8"): "I64",
    np.dtype("<i4"): "I32",
    np.dtype("<i2"): "I16",
    np.dtype("i1"): "I8",
    np.dtype("u1"): "U8",
    np.dtype("?"): "BOOL",
}
JSON_TYPES = {
    np.dtype("<f4"): "float32",
    np.dtype("<f8"): "float64",
    np.dtype("<f2"): "float16",
    np.dtype("<i8"): "int64",
    np.dtype("<i4"): "int32",
    np.dtype("u1"): "uint8",
    np.dtype("?"): "bool",
}


def little_endian(arr: np.ndarray) -> np.ndarray:
    arr = np.ascontiguousarray(arr)
    return arr.astype(arr.dtype.newbyteorder("<")) if arr.dtype.byteorder == ">" else arr


def to_base64(arr: np.ndarray) -> dict:
    """An array as the service's JSON tensor: {"b64", "shape", "dtype"}."""
    arr = little_endian(arr)
    return {
        "b64": base64.b64encode(arr.tobytes()).decode(),
        "shape": list(arr.shape),
        "dtype": JSON_TYPES[arr.dtype],
    }


def write_safetensors(tensors: dict[str, np.ndarray], metadata: dict[str, str] | None = None) -> bytes:
    header: dict = {"__metadata__": metadata} if metadata else {}
    buffers, offset = [], 0
    for name, arr in tensors.items():
        arr = little_endian(arr)
        raw = arr.tobytes()
        header[name] = {
            "dtype": SAFETENSORS_TYPES[arr.dtype],
            "shape": list(arr.shape),
            "data_offsets": [offset, offset + len(raw)],
        }
        buffers.append(raw)
        offset += len(raw)
    head = json.dumps(header, separators=(",", ":")).encode()
    head += b" " * (-len(head) % 8)  # the format pads the header to an 8-byte boundary
    return struct.pack("<Q", len(head)) + head + b"".join(buffers)
