"""The policy server's wire format: msgpack with numpy arrays, never pickle (numpy + msgpack only).

An array travels as a map ``{"__ndarray__": True, "dtype": "<f4", "shape": [H, A], "data": <bytes>}``
(little-endian, C order); only plain numeric and bool dtypes are accepted, and the byte count must
match the shape. Any msgpack implementation can read and write it, so a C++ or ROS client needs no
Python. Decoded arrays are read-only views of the message (copy one before writing into it).
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

_ALLOWED_KINDS = "biuf"  # bool, signed, unsigned, float: no objects, strings, structs or datetimes


class WireError(ValueError):
    """A message cannot be encoded or decoded; the text says what is wrong with it."""


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in _ALLOWED_KINDS or obj.dtype.fields is not None:
            raise WireError(f"cannot send an array of dtype {obj.dtype}; use a numeric or bool dtype")
        arr = obj.astype(obj.dtype.newbyteorder("<"), order="C", copy=False)  # keeps 0-d arrays 0-d
        data = memoryview(arr).cast("B") if arr.size else b""  # packed as bin without an extra copy
        return {"__ndarray__": True, "dtype": arr.dtype.str, "shape": list(arr.shape), "data": data}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, tuple):
        return list(obj)
    if isinstance(obj, int):  # msgpack hands over only the ints it cannot pack
        raise WireError(f"cannot send the integer {obj}: msgpack integers are within -2**63 .. 2**64 - 1")
    raise WireError(
        f"cannot send an object of type {type(obj).__name__}; send numbers, str, bytes, lists, dicts or arrays"
    )


def _decode(obj: dict[Any, Any]) -> Any:
    if obj.get("__ndarray__") is not True:
        return obj
    try:
        dtype = np.dtype(obj["dtype"])
        shape = tuple(int(s) for s in obj["shape"])
        data = obj["data"]
    except (KeyError, TypeError, ValueError) as exc:
        raise WireError(f"malformed array in message: {exc}") from exc
    if dtype.kind not in _ALLOWED_KINDS or dtype.fields is not None or dtype.byteorder == ">":
        raise WireError(
            f"array dtype {obj['dtype']!r} is not allowed; use a little-endian numeric or bool dtype"
        )
    if not isinstance(data, bytes) or any(s < 0 for s in shape):
        raise WireError("malformed array in message: 'data' must be bytes and 'shape' non-negative")
    expected = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if len(data) != expected:
        raise WireError(
            f"array of shape {list(shape)} and dtype {dtype.str} needs {expected} bytes, got {len(data)}"
        )
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def pack(obj: Any) -> bytes:
    """Encode a message (dicts, lists, numbers, str, bytes, numpy arrays) to msgpack bytes."""
    try:
        return msgpack.packb(obj, default=_encode, use_bin_type=True)
    except WireError:
        raise
    except (TypeError, ValueError, OverflowError) as exc:
        raise WireError(f"cannot encode message: {exc}") from exc


def unpack(data: bytes) -> Any:
    """Decode msgpack bytes from :func:`pack`; raises :class:`WireError` on anything malformed."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError(f"expected a binary message, got {type(data).__name__}; send msgpack bytes")
    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False, strict_map_key=False)
    except WireError:
        raise
    except Exception as exc:  # msgpack raises several types (ExtraData, FormatError, ValueError, ...)
        raise WireError(f"message is not valid msgpack: {type(exc).__name__}: {exc}") from exc
