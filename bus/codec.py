"""msgpack codec with numpy arrays carried as (dtype, shape, raw bytes): no per-element
Python work, exact round trip."""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

_ND = "__nd__"
ALLOWED_DTYPES = frozenset({"<f4", "<f8", "|b1", "<i8", "<i4"})


class CodecError(ValueError):
    """Bytes that are not a valid safehop message."""


def _default(obj: Any):
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj)
        if arr.dtype.str not in ALLOWED_DTYPES:
            raise TypeError(
                f"arrays of dtype {arr.dtype} are not carried; use float32/64, bool, int"
            )
        return {_ND: [arr.dtype.str, list(arr.shape), arr.tobytes()]}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _hook(obj: dict):
    if _ND in obj:
        dtype, shape, raw = obj[_ND]
        if dtype not in ALLOWED_DTYPES:
            raise CodecError(f"array dtype {dtype!r} not allowed")
        arr = np.frombuffer(raw, dtype=np.dtype(dtype))
        if int(np.prod(shape)) != arr.size:
            raise CodecError(f"array of shape {shape} does not match its {arr.size} elements")
        return arr.reshape(shape)
    return obj


def encode(message: dict) -> bytes:
    return msgpack.packb(message, default=_default, use_bin_type=True)


def decode(payload: bytes) -> dict:
    try:
        out = msgpack.unpackb(payload, object_hook=_hook, raw=False, strict_map_key=False)
    except CodecError:
        raise
    except Exception as err:  # msgpack raises several types for malformed input
        raise CodecError(f"undecodable message: {err}") from None
    if not isinstance(out, dict):
        raise CodecError(f"message is a {type(out).__name__}, not a map")
    return out
