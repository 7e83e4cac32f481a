"""msgpack codec with numpy arrays as a msgpack extension: one byte of dtype, one of rank,
the shape as little-endian uint16s (uint32s when a dimension needs it, flagged in the rank
byte), then the raw bytes. No per-element Python work, an exact round trip, and a few
bytes of framing per array."""

from __future__ import annotations

import math
import struct
from typing import Any

import msgpack
import numpy as np

ARRAY_EXT = 1
DTYPES = ("<f4", "<f8", "|b1", "<i8", "<i4", "|u1")
_CODE = {np.dtype(d): k for k, d in enumerate(DTYPES)}
MAX_RANK = 4


class CodecError(ValueError):
    """Bytes that are not a valid safehop message."""


def _default(obj: Any):
    if isinstance(obj, np.ndarray):
        code = _CODE.get(obj.dtype)
        if code is None or obj.ndim > MAX_RANK:
            raise TypeError(
                f"arrays of dtype {obj.dtype} and rank {obj.ndim} are not carried; use "
                f"{', '.join(DTYPES)} with rank <= {MAX_RANK}"
            )
        wide = any(n > 0xFFFF for n in obj.shape)
        dims = "I" if wide else "H"
        head = struct.pack(f"<BB{obj.ndim}{dims}", code, obj.ndim | (0x80 * wide), *obj.shape)
        return msgpack.ExtType(ARRAY_EXT, head + np.ascontiguousarray(obj).tobytes())
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


_DT = [np.dtype(d) for d in DTYPES]
_SHAPE_FORMATS = {
    (r, w): struct.Struct(f"<{r}{'I' if w == 4 else 'H'}") for r in range(5) for w in (2, 4)
}


def _ext_hook(code: int, data: bytes):
    if code != ARRAY_EXT or len(data) < 2:
        raise CodecError(f"unknown extension type {code}")
    dtype, rank, width = data[0], data[1] & 0x7F, 4 if data[1] & 0x80 else 2
    start = 2 + width * rank
    if dtype >= len(DTYPES) or rank > MAX_RANK or len(data) < start:
        raise CodecError(f"bad array header (dtype code {dtype}, rank {rank})")
    shape = _SHAPE_FORMATS[(rank, width)].unpack_from(data, 2)
    dt = _DT[dtype]
    if len(data) - start != dt.itemsize * math.prod(shape):
        raise CodecError(
            f"array of shape {shape} and dtype {dt} does not match its {len(data) - start} bytes"
        )
    return np.frombuffer(data, dtype=dt, offset=start).reshape(shape)


def encode(message: dict | list) -> bytes:
    return msgpack.packb(message, default=_default, use_bin_type=True)


def decode(payload: bytes) -> dict | list:
    try:
        out = msgpack.unpackb(payload, ext_hook=_ext_hook, raw=False, strict_map_key=False)
    except CodecError:
        raise
    except Exception as err:  # msgpack raises several types for malformed input
        raise CodecError(f"undecodable message: {err}") from None
    if not isinstance(out, (dict, list)):
        raise CodecError(f"message is a {type(out).__name__}, not a map or an array")
    return out


def raw_size(message: dict) -> int:
    """Bytes of the arrays a message carries: the payload that framing is measured against."""
    return sum(v.nbytes for v in message.values() if isinstance(v, np.ndarray))
