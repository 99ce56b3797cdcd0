"""Array transport: nested JSON lists, base64 little-endian buffers, and the safetensors binary
format (https://huggingface.co/docs/safetensors). safetensors bodies are read by the `safetensors`
package, which checks the header, every offset (in order, no overlap, no gap) and shape arithmetic
without overflow; this module wraps its errors in ours. Every decoder raises InputError naming the
field. The writers live in the client SDK (vadv2_client.codec): each side owns one direction."""

from __future__ import annotations

import base64
import binascii
import io
import json
import math

import numpy as np
import safetensors

from vadv2.contract.dtypes import dtype_names
from vadv2.contract.features import InputError

DTYPES = dtype_names("safetensors")
JSON_DTYPES = dtype_names("json")
MAX_DIMS = 8  # no input has more than 4; a bound keeps shape checks cheap


def element_count(field: str, shape, max_elements: int) -> int:
    """The number of elements of `shape`, refusing anything but a short list of non-negative
    ints and any product over `max_elements`. math.prod works on Python ints, so a shape such as
    [2**62, 4, 256] is refused instead of overflowing int64 on its way to reshape."""
    if (
        not isinstance(shape, list | tuple)
        or len(shape) > MAX_DIMS
        or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape)
    ):
        raise InputError(field, f"shape must be a list of at most {MAX_DIMS} non-negative integers")
    count = math.prod(shape)
    if count > max_elements:
        raise InputError(
            field, f"shape {list(shape)} holds {count} elements, over the limit of {max_elements}"
        )
    return count


def from_json_value(field: str, value, dtype: str, max_elements: int) -> np.ndarray:
    """A nested list, or {"b64": ..., "shape": [...], "dtype": ...} -> ndarray of `dtype`."""
    if isinstance(value, dict):
        return from_base64(field, value, max_elements)
    try:
        arr = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError, OverflowError, RecursionError):
        # OverflowError: 300 or -1 as uint8, a 400-digit integer as a float; RecursionError: nesting
        # deeper than numpy's limit.
        raise InputError(
            field, f"expected a rectangular nested list of {dtype} numbers within the type's range"
        ) from None
    if arr.dtype == object or arr.size > max_elements:
        raise InputError(
            field, f"expected a rectangular nested list of at most {max_elements} {dtype} numbers"
        )
    return arr


def from_base64(field: str, value: dict, max_elements: int) -> np.ndarray:
    keys = set(value)
    if keys != {"b64", "shape", "dtype"}:
        raise InputError(
            field, f"a base64 tensor needs exactly the keys b64, shape, dtype; got {sorted(keys)}"
        )
    name = value["dtype"]
    dtype = JSON_DTYPES.get(name) if isinstance(name, str) else None  # a list or dict is unhashable
    if dtype is None:
        raise InputError(field, f"dtype must be one of {sorted(JSON_DTYPES)}")
    shape = value["shape"]
    count = element_count(field, shape, max_elements)
    if not isinstance(value["b64"], str):
        raise InputError(field, "b64 must be a base64 string")
    try:
        raw = base64.b64decode(value["b64"], validate=True)
    except (binascii.Error, ValueError):
        raise InputError(field, "b64 is not valid base64") from None
    expected = count * np.dtype(dtype).itemsize
    if len(raw) != expected:
        raise InputError(field, f"{len(raw)} bytes do not match shape {shape} of {name} ({expected} bytes)")
    return np.frombuffer(raw, dtype=dtype).reshape(shape)


def read_safetensors(
    body: bytes, names: set[str], max_elements: int
) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """A safetensors buffer -> (tensors, metadata). Tensors must be named from `names`, as a JSON
    body may carry only known fields."""
    try:
        entries = safetensors.deserialize(body)
    except Exception as exc:  # SafetensorError, and whatever else the Rust side raises for bad input
        raise InputError("body", f"not a valid safetensors buffer ({str(exc)[:200]})") from None
    unknown = sorted(n for n, _ in entries if n not in names)
    if unknown:
        raise InputError(unknown[0], f"unknown tensors {unknown}; expected names from {sorted(names)}")
    tensors, total = {}, 0
    for name, entry in entries:
        dtype = DTYPES.get(entry["dtype"])
        if dtype is None:
            raise InputError(name, f"dtype {entry['dtype']} not supported; expected one of {sorted(DTYPES)}")
        total += element_count(name, entry["shape"], max_elements)
        if total > max_elements:
            raise InputError(name, f"the tensors hold more than {max_elements} elements in all")
        tensors[name] = np.frombuffer(entry["data"], dtype=dtype).reshape(entry["shape"])
    # The library has validated the header (length, JSON, string-to-string __metadata__), but
    # does not return its metadata for an in-memory buffer: read that one key from it.
    header_len = int.from_bytes(body[:8], "little")
    metadata = json.loads(body[8 : 8 + header_len]).get("__metadata__") or {}
    return tensors, metadata


WIDE_MODES = ("I", "I;16", "I;16B", "I;16L", "I;16N", "F")  # Pillow's modes above 8 bits per channel


def from_image(name: str, b64: str, height: int, width: int) -> np.ndarray:
    """A base64 PNG or JPEG frame -> (H, W) uint8 grey; refuses other formats, sizes and bombs."""
    from PIL import Image, UnidentifiedImageError

    if not isinstance(b64, str):
        raise InputError(name, "expected a base64 string")
    try:
        raw = base64.b64decode(b64, validate=True)
    except (binascii.Error, ValueError):
        raise InputError(name, "not valid base64") from None
    try:
        with Image.open(io.BytesIO(raw)) as img:
            if img.format not in ("PNG", "JPEG"):
                raise InputError(name, f"expected a PNG or JPEG image, got {img.format}")
            if img.size != (width, height):
                raise InputError(
                    name,
                    f"expected a {width}x{height} (width x height) image, got {img.size[0]}x{img.size[1]}",
                )
            if img.mode in WIDE_MODES:
                # Pillow's convert("L") clips these at 255: a 16-bit frame of ordinary content
                # came out 99.6 % white and was planned from without a word.
                raise InputError(
                    name,
                    f"expected 8 bits per channel, got image mode {img.mode}: scale it to 8-bit grey first",
                )
            return np.asarray(img.convert("L"), dtype=np.uint8)
    except Image.DecompressionBombError:
        # Raised by Image.open itself for a header claiming a huge size, before our size check.
        raise InputError(
            name, f"expected a {width}x{height} image; this one claims far more pixels"
        ) from None
    except InputError:
        raise
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError):
        # ValueError: Pillow's own limits, e.g. a text chunk that inflates past MAX_TEXT_MEMORY.
        raise InputError(name, "corrupt or unreadable image data") from None
