"""The one codec: pydantic model <-> msgpack bytes.

Decoding validates against the model; every failure is a :class:`DecodeError` whose
``reason`` is a short word for the stats counters.
"""

from __future__ import annotations

from typing import TypeVar

import msgpack
from pydantic import BaseModel, ValidationError

from sims.errors import DecodeError, first_error
from sims.messages import SCHEMA_VERSION

M = TypeVar("M", bound=BaseModel)


def encode(message: BaseModel) -> bytes:
    return msgpack.packb(message.model_dump(mode="python"), use_bin_type=True)


def decode(data: bytes | bytearray | memoryview, model: type[M]) -> M:
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=False)
    except Exception as exc:  # noqa: BLE001 - msgpack raises several unrelated types on bad bytes
        raise DecodeError("msgpack", f"not a msgpack payload ({type(exc).__name__})") from None
    return validate(obj, model)


def validate(obj: object, model: type[M]) -> M:
    """An unpacked msgpack object as ``model``; DecodeError with the reason."""
    if not isinstance(obj, dict):
        raise DecodeError("type", f"expected a map, got {type(obj).__name__}")
    header = obj.get("header")
    if isinstance(header, dict) and header.get("schema_version") != SCHEMA_VERSION:
        raise DecodeError(
            "version", f"schema_version {header.get('schema_version')!r}, expected {SCHEMA_VERSION}"
        )
    try:
        return model.model_validate(obj)
    except ValidationError as exc:
        raise DecodeError("schema", f"{model.__name__}.{first_error(exc, model.__name__)}") from None
