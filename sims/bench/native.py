"""msgspec structs mirroring sims.messages' KinematicsFrame, for the decode lever
(sims/bench/levers.py). No ``from __future__ import annotations`` here: msgspec resolves
the annotations of these module-level classes itself."""

from typing import Annotated, Literal

import msgspec


class HeaderS(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    seq: Annotated[int, msgspec.Meta(ge=0)]
    stamp_ns: Annotated[int, msgspec.Meta(ge=0)]
    schema_version: Literal[1] = 1
    source: Annotated[str, msgspec.Meta(max_length=96, pattern=r"^[A-Za-z0-9_.\-]*$")] = ""


class SideS(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    position: tuple[float, float, float]
    rotation: tuple[float, float, float, float, float, float, float, float, float]
    velocity: tuple[float, float, float] | None = None


class ArmS(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    leader: SideS
    follower: SideS
    following: bool = True
    gripper: float | None = None


class FrameS(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    header: HeaderS
    left: ArmS
    right: ArmS
    clutch: bool = False
    stale: bool = False
    phase: Literal["fine", "neutral", "coarse", "clutch"] | None = None
