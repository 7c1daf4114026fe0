"""Wire messages, the msgpack codec, and settings loading."""

from __future__ import annotations

import math
import os

import msgpack
import pytest
from pydantic import ValidationError

from sims.codec import decode, encode
from sims.config import Settings, load_settings
from sims.errors import ConfigError, DecodeError, SimsError
from sims.messages import (
    ArmKinematics,
    FcmModel,
    Features,
    Header,
    Intent,
    KinematicsFrame,
    ModelUpdate,
    Scale,
    Side,
    Stats,
)

H = Header(seq=12, stamp_ns=1_700_000_000_123_456_789)
ROT = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
S1 = Side(position=(0.1, -0.2, 0.3), rotation=ROT, velocity=(0.01, 0.02, -0.03))
S2 = Side(position=(0.0, 0.0, 0.0), rotation=ROT)  # velocity None


def all_messages():
    frame = KinematicsFrame(
        header=H,
        left=ArmKinematics(leader=S1, follower=S2),
        right=ArmKinematics(leader=S2, follower=S1, following=False),
        clutch=True,
        stale=False,
        phase="coarse",
    )
    return [
        H,
        S1,
        S2,
        ArmKinematics(leader=S1, follower=S2),
        frame,
        KinematicsFrame(header=H, left=frame.left, right=frame.right),  # phase None
        Features(header=H, arm="left", f1=0.25, f2=1.0, f3=0.0),
        Intent(header=H, arm="right", impl="fcm", scores=(0.1, 0.2, 0.3), label=2, confidence=0.7, model_version=3),
        Scale(header=H, msf=0.3, msf_left=0.3, msf_right=0.25, failsafe=True),
        FcmModel(
            version=1,
            m=2.0,
            weights=(1.0, 0.5, 0.25),
            centers={"f1": (0.0, 0.5, 1.0), "f2": (0.1, 0.2, 0.3), "f3": (0.0, 0.4, 0.8)},
            provenance={"by": "test", "n": 3},
        ),
        ModelUpdate(
            header=H,
            arm="left",
            model=FcmModel(
                version=2,
                m=2.0,
                weights=(1.0, 1.0, 1.0),
                centers={"f1": (0.0, 0.5, 1.0), "f2": (0.1, 0.2, 0.3), "f3": (0.0, 0.4, 0.8)},
            ),
        ),
        Stats(
            header=H,
            service="arbiter",
            instance="a1",
            stamp_ns=5,
            uptime_s=1.5,
            received=10,
            published=9,
            dropped={"schema": 1},
            step_us_p50=3.0,
            step_us_p99=None,
            extra={"k": 1, "s": "x", "f": 0.5, "n": None},
        ),
    ]


@pytest.mark.parametrize("msg", all_messages(), ids=lambda m: type(m).__name__)
def test_round_trip(msg):
    data = encode(msg)
    assert isinstance(data, bytes)
    back = decode(data, type(msg))
    assert back == msg
    assert type(back) is type(msg)
    # and from bytearray / memoryview
    assert decode(bytearray(data), type(msg)) == msg
    assert decode(memoryview(data), type(msg)) == msg


def test_every_message_type_covered():
    names = {type(m).__name__ for m in all_messages()}
    assert names >= {"Header", "Side", "ArmKinematics", "KinematicsFrame", "Features", "Intent", "Scale",
                     "FcmModel", "Stats"}


def _reason(data, model):
    with pytest.raises(DecodeError) as ei:
        decode(data, model)
    assert isinstance(ei.value, SimsError)
    return ei.value.reason


def _features_obj(**over):
    obj = {"header": {"seq": 1, "stamp_ns": 2, "schema_version": 1}, "arm": "left", "f1": 0.1, "f2": 0.2, "f3": 0.3}
    obj.update(over)
    return obj


def test_decode_random_bytes_is_msgpack():
    # 0xc1 is never used in msgpack; truncated map header also invalid
    assert _reason(b"\xc1\xc1\xc1", Features) == "msgpack"
    assert _reason(b"\x85\xa3abc", Features) == "msgpack"  # map of 5, truncated
    assert _reason(b"", Features) == "msgpack"


def test_decode_list_is_type():
    assert _reason(msgpack.packb([1, 2, 3]), Features) == "type"
    assert _reason(msgpack.packb(3), Features) == "type"


def test_decode_wrong_schema_version():
    obj = _features_obj(header={"seq": 1, "stamp_ns": 2, "schema_version": 2})
    assert _reason(msgpack.packb(obj), Features) == "version"


def test_decode_good_payload():
    f = decode(msgpack.packb(_features_obj()), Features)
    assert (f.arm, f.f1, f.f2, f.f3, f.header.seq) == ("left", 0.1, 0.2, 0.3, 1)


def test_decode_missing_field_is_schema():
    obj = _features_obj()
    del obj["f2"]
    assert _reason(msgpack.packb(obj), Features) == "schema"


def test_decode_nan_is_schema():
    assert _reason(msgpack.packb(_features_obj(f1=math.nan)), Features) == "schema"
    assert _reason(msgpack.packb(_features_obj(f1=math.inf)), Features) == "schema"
    scale = {"header": {"seq": 1, "stamp_ns": 2, "schema_version": 1}, "msf": math.nan, "msf_left": 0.2,
             "msf_right": 0.2}
    assert _reason(msgpack.packb(scale), Scale) == "schema"


def test_decode_extra_field_is_schema():
    assert _reason(msgpack.packb(_features_obj(extra=1)), Features) == "schema"


def test_decode_out_of_range_is_schema():
    assert _reason(msgpack.packb(_features_obj(f1=1.5)), Features) == "schema"
    assert _reason(msgpack.packb(_features_obj(arm="middle")), Features) == "schema"


def test_decode_error_message_names_field():
    obj = _features_obj()
    del obj["f2"]
    with pytest.raises(DecodeError, match="f2"):
        decode(msgpack.packb(obj), Features)


@pytest.mark.parametrize("msg", all_messages(), ids=lambda m: type(m).__name__)
def test_messages_are_frozen(msg):
    field = next(iter(type(msg).model_fields))
    with pytest.raises(ValidationError):
        setattr(msg, field, getattr(msg, field))


def test_messages_forbid_extra_and_nan():
    with pytest.raises(ValidationError):
        Header(seq=1, stamp_ns=1, bogus=1)
    with pytest.raises(ValidationError):
        Scale(header=H, msf=math.nan, msf_left=0.2, msf_right=0.2)
    with pytest.raises(ValidationError):
        Header(seq=-1, stamp_ns=0)


# ---------------------------------------------------------------- config


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch):
    for k in list(os.environ):
        if k.upper().startswith("SIMS_"):
            monkeypatch.delenv(k)


def test_defaults():
    s = load_settings()
    assert isinstance(s, Settings)
    assert (s.msf_min, s.msf_max, s.v_ref, s.window, s.rate_hz) == (0.2, 0.4, 0.2, 30, 60.0)
    assert s.msf_start == 0.2  # msf_init default: msf_min
    assert s.arms == ("left", "right")


@pytest.mark.parametrize(
    "over,name",
    [
        ({"msf_min": 0.4, "msf_max": 0.4}, "msf_min"),
        ({"msf_min": 0.5, "msf_max": 0.4}, "msf_min"),
        ({"weights": (1.0, -0.5, 1.0)}, "weights"),
        ({"weights": (0.0, 0.0, 0.0)}, "weights"),
        ({"m": 1.0}, "'m'"),
        ({"m": 0.5}, "'m'"),
        ({"arms": ("left", "middle")}, "arms"),
        ({"v_ref": -1.0}, "v_ref"),
        ({"window": 0}, "window"),
    ],
)
def test_config_errors_name_the_setting(over, name):
    with pytest.raises(ConfigError) as ei:
        load_settings(**over)
    assert name in str(ei.value)


def test_config_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_settings(tmp_path / "nope.toml")


def test_config_toml_syntax_error(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("v_ref = = 1\n")
    with pytest.raises(ConfigError):
        load_settings(p)


def test_config_toml_file(tmp_path):
    p = tmp_path / "sims.toml"
    p.write_text('msf_max = 0.5\nv_ref = 0.3\nwindow = 10\n[zenoh]\nmode = "client"\n')
    s = load_settings(p)
    assert (s.msf_max, s.v_ref, s.window, s.zenoh.mode) == (0.5, 0.3, 10, "client")
    assert s.msf_min == 0.2  # default kept


def test_config_toml_invalid_value_names_setting(tmp_path):
    p = tmp_path / "sims.toml"
    p.write_text("msf_min = 0.5\nmsf_max = 0.4\n")
    with pytest.raises(ConfigError, match="msf_min"):
        load_settings(p)


def test_config_precedence(tmp_path, monkeypatch):
    p = tmp_path / "sims.toml"
    p.write_text("v_ref = 0.3\nwindow = 10\nfd_alpha = 0.9\n[zenoh]\nmode = \"client\"\n")
    monkeypatch.setenv("SIMS_V_REF", "0.25")
    monkeypatch.setenv("SIMS_WINDOW", "12")
    monkeypatch.setenv("SIMS_ZENOH__MODE", "router")
    s = load_settings(p, v_ref=0.35, fd_alpha=None)  # None overrides are ignored
    assert s.v_ref == 0.35  # CLI > env > file
    assert s.window == 12  # env > file
    assert s.fd_alpha == 0.9  # file > default
    assert s.zenoh.mode == "router"  # nested env > file
    assert s.min_speed == 1e-6  # default


def test_config_env_without_file(monkeypatch):
    monkeypatch.setenv("SIMS_MSF_MAX", "0.6")
    monkeypatch.setenv("SIMS_WEIGHTS", "[1, 2, 3]")
    s = load_settings()
    assert s.msf_max == 0.6 and s.weights == (1.0, 2.0, 3.0)
    assert load_settings(msf_max=0.7).msf_max == 0.7


def test_config_env_invalid_names_setting(monkeypatch):
    monkeypatch.setenv("SIMS_M", "1.0")
    with pytest.raises(ConfigError, match="'m'"):
        load_settings()


def test_config_json_file(tmp_path):
    p = tmp_path / "sims.json"
    p.write_text('{"window": 7, "arms": ["left"]}')
    s = load_settings(p)
    assert s.window == 7 and s.arms == ("left",)
