"""Malformed and hostile payloads for a message type, seeded, by the reason a service
must give when it drops them (the DecodeError reason, or None for payloads that are
valid messages and must be processed)."""

from __future__ import annotations

import math
import random
from collections.abc import Iterator

import msgpack
from pydantic import BaseModel

from sims.codec import encode


def _mutate_value(rng: random.Random, v):
    choice = rng.randrange(7)
    if choice == 0:
        return float("nan")
    if choice == 1:
        return rng.choice([float("inf"), -float("inf")])
    if choice == 2:
        return "x" * rng.randrange(0, 40)
    if choice == 3:
        return [rng.random() for _ in range(rng.randrange(0, 50))]
    if choice == 4:
        return None
    if choice == 5:
        return {"nested": v}
    return -(10 ** rng.randrange(1, 18))  # msgpack ints are 64-bit


def _paths(obj, prefix=()):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield (*prefix, k)
            yield from _paths(v, (*prefix, k))


def _set(obj, path, value):
    for k in path[:-1]:
        obj = obj[k]
    obj[path[-1]] = value


def payloads(valid: BaseModel, n: int, seed: int = 0, huge_every: int = 2000) -> Iterator[tuple[bytes, str | None]]:
    """``n`` payloads derived from one valid message, each with its expected reason."""
    rng = random.Random(seed)
    good = valid.model_dump(mode="python")
    raw = encode(valid)
    paths = [p for p in _paths(good) if p != ("header",)]
    for i in range(n):
        kind = i % 8
        if i % huge_every == huge_every - 1:
            obj = dict(good)
            obj[paths[0][0]] = [0.0] * 100_000  # a huge array where a field is expected
            yield msgpack.packb(obj), "schema"
        elif kind == 0:  # random bytes
            data = rng.randbytes(rng.randrange(1, 64))
            try:
                obj = msgpack.unpackb(data)
            except Exception:  # noqa: BLE001 - whatever msgpack raises: bytes it cannot unpack
                yield data, "msgpack"
                continue
            yield data, ("type" if not isinstance(obj, dict) else "schema")
        elif kind == 1:  # truncated
            yield raw[: rng.randrange(0, len(raw) - 1)], None  # reason decided below
        elif kind == 2:  # not a map
            yield msgpack.packb(rng.choice([[1, 2, 3], 7, "frame", 1.5, True, None])), "type"
        elif kind == 3:  # wrong schema version
            obj = {**good, "header": {**good["header"], "schema_version": rng.choice([0, 2, 99, "1"])}}
            yield msgpack.packb(obj), "version"
        elif kind == 4:  # a field of the wrong type, NaN or inf
            obj = msgpack.unpackb(raw, use_list=True)
            path = rng.choice(paths)
            try:
                _set(obj, path, _mutate_value(rng, None))
            except (TypeError, IndexError):
                pass
            yield msgpack.packb(obj), "schema-or-valid"
        elif kind == 5:  # an unknown field
            yield msgpack.packb({**good, f"extra{rng.randrange(9)}": 1}), "schema"
        elif kind == 6:  # a missing field
            obj = dict(good)
            obj.pop(rng.choice([k for k in good if k != "header"]))
            yield msgpack.packb(obj), "schema"
        else:  # bytes where a map was
            yield msgpack.packb(rng.randbytes(rng.randrange(0, 32))), "type"


def expected_reason(data: bytes, model: type[BaseModel], stated: str | None) -> str | None:
    """The reason the codec gives (resolving the cases the generator cannot know)."""
    from sims.codec import decode
    from sims.errors import DecodeError

    try:
        decode(data, model)
    except DecodeError as exc:
        return exc.reason
    return None


def finite(x: float) -> bool:
    return isinstance(x, float) and math.isfinite(x)
