"""The one table of element types: each row a numpy type and its names in the forms that carry
tensors (JSON b64 tensors and manifests, safetensors bodies, OIP v2). None: not accepted there."""

from __future__ import annotations

# numpy (little-endian), JSON / manifest, safetensors, OIP v2
_ROWS = (
    ("<f4", "float32", "F32", "FP32"),
    ("<f8", "float64", "F64", "FP64"),
    ("<f2", "float16", "F16", "FP16"),
    ("<i8", "int64", "I64", "INT64"),
    ("<i4", "int32", "I32", "INT32"),
    ("<i2", None, "I16", None),
    ("|i1", None, "I8", None),
    ("|u1", "uint8", "U8", "UINT8"),
    ("|b1", "bool", "BOOL", "BOOL"),
)
_COLUMN = {"json": 1, "safetensors": 2, "v2": 3}


def dtype_names(form: str) -> dict[str, str]:
    """{name in `form` ("json", "safetensors" or "v2"): numpy type code} for the types it accepts."""
    column = _COLUMN[form]
    return {row[column]: row[0] for row in _ROWS if row[column] is not None}
