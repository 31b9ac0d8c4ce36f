import logging
import struct

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agents.types import ShareMessage
from swarm.keys import KeyExprError, Keys
from swarm.wire.control import FaultCommand, RunCommand, decode_control, encode_control
from swarm.wire.fields import Limits
from swarm.wire.rejects import REJECT_KINDS, RejectCounter, WireError
from swarm.wire.sensor import decode_sensor, encode_sensor
from swarm.wire.share import decode_bundle, decode_share, encode_bundle, encode_share


def _share(sender=3, tick=10, obst=None, expl=None, codec="latent"):
    rng = np.random.default_rng(sender)
    return ShareMessage(
        sender=sender, tick=tick,
        position=np.array([12.25, 200.5]), velocity=np.array([-0.5, 1e-3]), target=np.array([30.0, 40.0]),
        obstacles=rng.standard_normal(2048).astype(np.float32) if obst is None else obst,
        explored=rng.standard_normal(2048).astype(np.float32) if expl is None else expl,
        codec=codec,
    )


def _sensor_args(p=61, robot=3, seed=0):
    rng = np.random.default_rng(seed)
    sensed = rng.random((p, p)) < 0.6
    obst = sensed & (rng.random((p, p)) < 0.3)
    return dict(tick=5, robot=robot, pos=[100.125, 50.5], vel=[1.0, -2.0], origin=[-10, 70], sensed=sensed, obstacles=obst)


def _raw(data):
    return msgpack.unpackb(data, raw=False)


def _repack(obj):
    return msgpack.packb(obj, use_bin_type=True)


def _kind(fn, *args, **kw):
    with pytest.raises(WireError) as info:
        fn(*args, **kw)
    return info.value.kind


# ---- round trips -------------------------------------------------------------------------------


@pytest.mark.parametrize("p", [1, 7, 61, 63])
def test_sensor_round_trip(p):
    a = _sensor_args(p)
    f = decode_sensor(encode_sensor(**a), expect_id=3, window=p)
    assert (f.tick, f.robot) == (5, 3)
    assert f.pos.dtype == np.float64 and f.pos.tolist() == [100.125, 50.5] and f.vel.tolist() == [1.0, -2.0]
    assert f.patch.origin.tolist() == [[-10, 70]] and f.patch.origin.dtype == np.int64
    assert f.patch.sensed.shape == (1, p, p) and (f.patch.sensed[0] == a["sensed"]).all()
    assert (f.patch.obstacles[0] == a["obstacles"]).all()


def test_sensor_float64_state_is_exact():
    a = _sensor_args()
    a["pos"] = [np.nextafter(1 / 3, 1), np.pi]
    f = decode_sensor(encode_sensor(**a))
    assert f.pos.tobytes() == np.array(a["pos"], dtype=np.float64).tobytes()


@pytest.mark.parametrize("dtype", [np.float32, np.float16, np.int8])
def test_share_round_trip_arrays(dtype):
    rng = np.random.default_rng(1)
    obst = (rng.standard_normal((2, 1024)) * 10).astype(dtype)
    m = _share(obst=obst, expl=obst[::-1].copy())
    d = decode_share(encode_share(m), expect_id=3)
    assert d.sender == 3 and d.tick == 10 and d.codec == "latent"
    assert d.obstacles.dtype == np.dtype(dtype) and d.obstacles.shape == (2, 1024)
    assert d.obstacles.tobytes() == obst.tobytes() and d.explored.tobytes() == obst[::-1].tobytes()
    assert d.position.tolist() == [12.25, 200.5] and d.target.tolist() == [30.0, 40.0]
    assert d.obstacles.flags.writeable


def test_share_round_trip_lossless_bytes():
    m = _share(obst=b"\x00\x01" * 100, expl=bytes(range(256)), codec="bits")
    d = decode_share(encode_share(m))
    assert d.obstacles == m.obstacles and d.explored == m.explored and d.codec == "bits"


def test_share_big_endian_input_is_sent_little_endian():
    m = _share(obst=np.arange(4, dtype=">f4"), expl=b"")
    d = decode_share(encode_share(m))
    assert d.obstacles.tolist() == [0.0, 1.0, 2.0, 3.0]


def test_arrays_travel_as_raw_bytes_not_lists():
    raw = _raw(encode_share(_share()))
    assert isinstance(raw["obst"]["data"], bytes) and len(raw["obst"]["data"]) == 2048 * 4
    assert isinstance(raw["pos"], bytes) and len(raw["pos"]) == 16
    raw = _raw(encode_sensor(**_sensor_args()))
    assert isinstance(raw["sensed"], bytes) and len(raw["sensed"]) == (61 * 61 + 7) // 8


def test_bundle_round_trip_and_forwarding_bytes():
    a, b = _share(sender=1), _share(sender=2, obst=b"x", expl=b"y", codec="bits")
    data = encode_bundle(4, 11, [encode_share(a), b])
    bundle = decode_bundle(data, expect_id=4)
    assert bundle.receiver == 4 and bundle.tick == 11
    assert [m.sender for m in bundle.messages] == [1, 2]
    assert bundle.messages[0].obstacles.tobytes() == a.obstacles.tobytes()
    assert decode_bundle(encode_bundle(0, 0, [])).messages == []


@pytest.mark.parametrize("cmd", [
    FaultCommand("set", loss=0.3),
    FaultCommand("set", noise=0.01, latency=10, seq=7),
    FaultCommand("set", loss=1.0, link=(0, 1), down=True),
    FaultCommand("set", partition=((0, 1, 2), (3, 4))),
    FaultCommand("clear"),
    FaultCommand("clear", link=(2, 3)),
    RunCommand("start"),
    RunCommand("stop", reason="done", tick=900, seq=2),
])
def test_control_round_trip(cmd):
    assert decode_control(encode_control(cmd)) == cmd


# ---- malformed variants --------------------------------------------------------------------------


def test_truncated():
    cases = [
        (decode_share, encode_share(_share())),
        (decode_sensor, encode_sensor(**_sensor_args())),
        (decode_bundle, encode_bundle(4, 1, [_share(sender=1)])),
        (decode_control, encode_control(RunCommand("stop"))),
    ]
    for decode, data in cases:
        for cut in (0, 1, 2, len(data) // 2, len(data) - 1):
            assert _kind(decode, data[:cut]) == "truncated"


def test_extra_bytes_and_not_msgpack():
    assert _kind(decode_share, encode_share(_share()) + b"\x00") == "extra_data"
    assert _kind(decode_share, b"\xc1") == "not_msgpack"
    assert _kind(decode_share, b"\x91" * 100_000) == "not_msgpack"  # nesting too deep
    assert _kind(decode_share, "a string") == "bad_type"
    assert _kind(decode_share, _repack([1, 2, 3])) == "bad_type"


def test_wrong_version_and_type():
    raw = _raw(encode_share(_share()))
    for v in (0, 2, "1", None, 1.0, True):
        assert _kind(decode_share, _repack({**raw, "v": v})) == "bad_version"
    no_v = dict(raw)
    del no_v["v"]
    assert _kind(decode_share, _repack(no_v)) == "bad_version"
    assert _kind(decode_share, _repack({**raw, "t": "sensor"})) == "bad_type"
    assert _kind(decode_sensor, encode_share(_share())) == "bad_type"
    assert _kind(decode_control, encode_share(_share())) == "bad_type"


def test_missing_and_unknown_fields():
    raw = _raw(encode_share(_share()))
    for name in ("id", "tick", "pos", "codec", "obst", "expl"):
        broken = dict(raw)
        del broken[name]
        assert _kind(decode_share, _repack(broken)) == "missing_field"
    assert _kind(decode_share, _repack({**raw, "evil": 1})) == "bad_field"


def test_wrong_field_types():
    raw = _raw(encode_share(_share()))
    assert _kind(decode_share, _repack({**raw, "id": "3"})) == "bad_field"
    assert _kind(decode_share, _repack({**raw, "id": True})) == "bad_field"
    assert _kind(decode_share, _repack({**raw, "tick": 1.5})) == "bad_field"
    assert _kind(decode_share, _repack({**raw, "pos": [1.0, 2.0]})) == "bad_field"  # list of floats
    assert _kind(decode_share, _repack({**raw, "obst": [1.0, 2.0]})) == "bad_field"
    assert _kind(decode_share, _repack({**raw, "codec": b"latent"})) == "bad_field"
    assert _kind(decode_share, _repack({**raw, "codec": "no spaces"})) == "bad_value"
    assert _kind(decode_share, _repack({**raw, "pos": b"\x00" * 8})) == "bad_shape"


def test_wrong_dtype_and_shape():
    raw = _raw(encode_share(_share()))
    arr = raw["obst"]
    for dt in ("float64", "<f4", "object", 5, None):
        assert _kind(decode_share, _repack({**raw, "obst": {**arr, "dtype": dt}})) == "bad_dtype"
    for shape in ([2047], [2, 1023], [4096], [], [0], [-2048], [2048.0], "2048", [1] * 5):
        assert _kind(decode_share, _repack({**raw, "obst": {**arr, "shape": shape}})) == "bad_shape"
    assert _kind(decode_share, _repack({**raw, "obst": {**arr, "data": arr["data"][:-1]}})) == "bad_shape"
    assert _kind(decode_share, _repack({**raw, "obst": {"dtype": "float32", "shape": [1]}})) == "missing_field"
    assert _kind(decode_sensor, encode_sensor(**_sensor_args(61)), window=31) == "bad_shape"
    sraw = _raw(encode_sensor(**_sensor_args(61)))
    assert _kind(decode_sensor, _repack({**sraw, "p": 60})) == "bad_shape"
    assert _kind(decode_sensor, _repack({**sraw, "sensed": sraw["sensed"][:-1]})) == "bad_shape"


def test_not_finite():
    for bad in (np.nan, np.inf, -np.inf):
        obst = np.zeros(2048, np.float32)
        obst[17] = bad
        data = encode_share(_share(obst=obst))
        assert _kind(decode_share, data) == "not_finite"
        f16 = np.zeros(8, np.float16)
        f16[0] = bad
        assert _kind(decode_share, encode_share(_share(expl=f16))) == "not_finite"
        raw = _raw(encode_share(_share()))
        assert _kind(decode_share, _repack({**raw, "vel": struct.pack("<2d", 0.0, bad)})) == "not_finite"
        a = _sensor_args()
        a["pos"] = [bad, 1.0]
        assert _kind(decode_sensor, encode_sensor(**a)) == "not_finite"
    # large finite float32 values are fine (the float64 sum cannot overflow)
    big = np.full(2048, np.finfo(np.float32).max, np.float32)
    assert decode_share(encode_share(_share(obst=big))).obstacles.max() == big.max()
    assert _kind(decode_control, _repack({"v": 1, "t": "faults", "op": "set", "noise": float("nan")})) == "not_finite"


def test_huge_lengths_rejected_before_allocating():
    raw = _raw(encode_share(_share()))
    arr = raw["obst"]
    huge = {**arr, "shape": [1 << 30, 1 << 30]}
    assert _kind(decode_share, _repack({**raw, "obst": huge})) == "too_large"
    # a msgpack bin / array header that claims 2 GiB with a few bytes behind it
    assert _kind(decode_share, b"\x81\xa1v\xc6" + struct.pack(">I", 2**31) + b"abc") == "truncated"
    assert _kind(decode_share, b"\xdd" + struct.pack(">I", 2**31) + b"abc") == "too_large"
    assert _kind(decode_share, b"\xdf" + struct.pack(">I", 2**31) + b"abc") == "too_large"
    sraw = _raw(encode_sensor(**_sensor_args()))
    assert _kind(decode_sensor, _repack({**sraw, "p": 10**9})) == "too_large"
    small = Limits(max_message_bytes=1000)
    assert _kind(decode_share, encode_share(_share()), limits=small) == "too_large"
    lim = Limits(max_payload_bytes=100)
    assert _kind(decode_share, encode_share(_share(obst=b"x" * 101, expl=b"")), limits=lim) == "too_large"
    bundle = encode_bundle(0, 0, [encode_share(_share(sender=1))] * 3)
    assert _kind(decode_bundle, bundle, limits=Limits(max_bundle=2)) == "too_large"


def test_id_mismatch():
    assert _kind(decode_share, encode_share(_share(sender=3)), expect_id=4) == "id_mismatch"
    assert _kind(decode_sensor, encode_sensor(**_sensor_args(robot=2)), expect_id=1) == "id_mismatch"
    assert _kind(decode_bundle, encode_bundle(4, 1, []), expect_id=5) == "id_mismatch"
    # a robot never gets its own message back
    assert _kind(decode_bundle, encode_bundle(4, 1, [_share(sender=4)])) == "bad_value"


def test_bad_values():
    raw = _raw(encode_share(_share()))
    assert _kind(decode_share, _repack({**raw, "id": 255})) == "bad_value"
    assert _kind(decode_share, _repack({**raw, "id": -1})) == "bad_value"
    assert _kind(decode_share, _repack({**raw, "tick": -1})) == "bad_value"
    assert _kind(decode_share, _repack({**raw, "pos": struct.pack("<2d", 1e300, 0)})) == "bad_value"
    a = _sensor_args(5)
    a["obstacles"] = a["obstacles"].copy()
    a["obstacles"][~a["sensed"]] = True  # obstacles outside the sensed cells
    assert _kind(decode_sensor, encode_sensor(**a)) == "bad_value"
    sraw = _raw(encode_sensor(**_sensor_args(5)))
    padded = sraw["sensed"][:-1] + bytes([sraw["sensed"][-1] | 0x80])  # 25 cells: bit 31 is padding
    assert _kind(decode_sensor, _repack({**sraw, "sensed": padded})) == "bad_value"


@pytest.mark.parametrize("obj,kind", [
    ({"op": "set"}, "missing_field"),
    ({"op": "explode"}, "bad_value"),
    ({"op": "set", "loss": 1.5}, "bad_value"),
    ({"op": "set", "loss": "0.5"}, "bad_field"),
    ({"op": "set", "loss": True}, "bad_field"),
    ({"op": "set", "noise": -0.1}, "bad_value"),
    ({"op": "set", "latency": 0.5}, "bad_field"),
    ({"op": "set", "latency": -1}, "bad_value"),
    ({"op": "set", "loss": 0.1, "link": [1]}, "bad_shape"),
    ({"op": "set", "loss": 0.1, "link": [1, 1]}, "bad_value"),
    ({"op": "set", "loss": 0.1, "link": [1, 999]}, "bad_value"),
    ({"op": "set", "down": 1}, "bad_field"),
    ({"op": "set", "partition": [[0, 1], [1, 2]]}, "bad_value"),
    ({"op": "set", "partition": [[0, 1], []]}, "bad_value"),
    ({"op": "set", "partition": [[0, "1"]]}, "bad_field"),
    ({"op": "set", "loss": 0.1, "rogue": 1}, "bad_field"),
    ({"op": "clear", "loss": 0.1}, "bad_field"),
])
def test_bad_fault_commands(obj, kind):
    assert _kind(decode_control, _repack({"v": 1, "t": "faults", **obj})) == kind


def test_bad_run_commands():
    assert _kind(decode_control, _repack({"v": 1, "t": "run", "op": "pause"})) == "bad_value"
    assert _kind(decode_control, _repack({"v": 1, "t": "run", "op": "stop", "reason": 3})) == "bad_field"
    assert _kind(decode_control, _repack({"v": 1, "t": "run", "op": "stop", "reason": "x" * 1000})) == "too_large"
    with pytest.raises(WireError):  # the encoder validates what it sends
        encode_control(FaultCommand("set", loss=2.0))


def test_decoders_accept_bytes_like_payloads():
    data = encode_share(_share())
    assert decode_share(bytearray(data)).sender == 3
    assert decode_share(memoryview(data)).sender == 3

    class ZBytesLike:
        def to_bytes(self):
            return data

    assert decode_share(ZBytesLike()).sender == 3


# ---- reject counter -----------------------------------------------------------------------------


def test_reject_counter_counts_and_logs_once(caplog):
    rc = RejectCounter("sim")
    with caplog.at_level(logging.WARNING, logger="swarm.rejects.sim"):
        for _ in range(5):
            with rc.guard():
                decode_share(b"\xc1")
                raise AssertionError("not reached")
        with rc.guard():
            decode_share(encode_share(_share(sender=1)), expect_id=2)
        with rc.guard():
            Keys("r").robot_of("swarm/r/robot/x/sensor", "sensor")
        rc.count("bad_crc", "from the MAVLink parser")
    assert rc.snapshot() == {"not_msgpack": 5, "id_mismatch": 1, "bad_key": 1, "bad_crc": 1}
    assert rc["not_msgpack"] == 5 and rc["nothing"] == 0 and rc.total == 8
    logged = [r for r in caplog.records if r.name == "swarm.rejects.sim"]
    assert len(logged) == 4
    assert "not_msgpack" in logged[0].getMessage()


def test_guard_lets_other_errors_through():
    rc = RejectCounter("x")
    with pytest.raises(ZeroDivisionError), rc.guard():
        raise ZeroDivisionError("not a wire error")
    assert rc.total == 0
    assert issubclass(WireError, ValueError) and issubclass(KeyExprError, ValueError)


# ---- property-based: random and mutated bytes never raise anything but WireError -----------------

_DECODERS = [
    lambda b: decode_sensor(b, expect_id=3),
    lambda b: decode_share(b, expect_id=3),
    lambda b: decode_bundle(b, expect_id=4),
    decode_control,
]
_SEEDS = [
    encode_sensor(**_sensor_args(9)),
    encode_share(_share(obst=np.arange(16, dtype=np.float16), expl=b"abc")),
    encode_bundle(4, 2, [_share(sender=1, obst=np.arange(8, dtype=np.int8), expl=b"")]),
    encode_control(FaultCommand("set", loss=0.2, partition=((0, 1), (2,)))),
    encode_control(RunCommand("stop", reason="r")),
]


def _decode_all(data):
    for decode in _DECODERS:
        try:
            decode(data)
        except WireError as exc:
            assert exc.kind in REJECT_KINDS


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=512))
def test_random_bytes_only_raise_wire_error(data):
    _decode_all(data)


@settings(max_examples=1000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(_SEEDS), st.data())
def test_mutated_messages_only_raise_wire_error(seed, data):
    buf = bytearray(seed)
    for _ in range(data.draw(st.integers(1, 4))):
        op = data.draw(st.sampled_from(["flip", "cut", "insert", "delete"]))
        if not buf:
            break
        i = data.draw(st.integers(0, len(buf) - 1))
        if op == "flip":
            buf[i] ^= data.draw(st.integers(1, 255))
        elif op == "cut":
            del buf[i:]
        elif op == "insert":
            buf[i:i] = data.draw(st.binary(min_size=1, max_size=8))
        else:
            del buf[i]
    _decode_all(bytes(buf))


_msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**64 + 1, 2**64 - 1) | st.floats() | st.text(max_size=8)
    | st.binary(max_size=16),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=6), children, max_size=4),
    max_leaves=12,
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(_SEEDS), st.dictionaries(
    st.sampled_from(["v", "t", "id", "tick", "pos", "vel", "target", "origin", "p", "sensed", "obst", "expl",
                     "codec", "to", "msgs", "op", "loss", "noise", "latency", "link", "partition", "down", "seq"]),
    _msgpack_values, max_size=4))
def test_structured_garbage_only_raises_wire_error(seed, patch):
    obj = {**_raw(seed), **patch}
    try:
        data = msgpack.packb(obj, use_bin_type=True)
    except (OverflowError, ValueError, TypeError):
        return
    _decode_all(data)


# ---- sensed robots in the sensor frame -----------------------------------------------------------

_ROBOTS = (np.array([0, 4, 9]), np.array([[1.5, 2.0], [100.0, 60.25], [3.0, 4.0]]),
           np.array([[0.1, -0.2], [0.0, 0.0], [9.5, -9.5]]))


def test_sensor_frame_carries_the_sensed_robots_exactly():
    f = decode_sensor(encode_sensor(**_sensor_args(), robots=_ROBOTS), expect_id=3, window=61, expect_robots=True)
    r = f.patch.robots
    assert r is not None and r.ids.tolist() == [[0, 4, 9]]
    assert np.array_equal(r.position[0], _ROBOTS[1]) and np.array_equal(r.velocity[0], _ROBOTS[2])
    # padding slots of a batch row are left out; nobody in range is an empty, present list
    padded = (np.array([5, -1]), np.array([[1.0, 1.0], [0.0, 0.0]]), np.zeros((2, 2)))
    f = decode_sensor(encode_sensor(**_sensor_args(), robots=padded))
    assert f.patch.robots is not None and f.patch.robots.ids.tolist() == [[5]]
    empty = (np.zeros(0, int), np.zeros((0, 2)), np.zeros((0, 2)))
    f = decode_sensor(encode_sensor(**_sensor_args(), robots=empty), expect_robots=True)
    assert f.patch.robots is not None and f.patch.robots.ids.shape == (1, 0)
    assert decode_sensor(encode_sensor(**_sensor_args())).patch.robots is None


def test_malformed_sensed_robots_are_rejected():
    raw = _raw(encode_sensor(**_sensor_args(), robots=_ROBOTS))
    nan = struct.pack("<2d", float("nan"), 0.0)
    cases = {
        "missing_field": [{k: v for k, v in raw.items() if k != "rvel"}],
        "bad_value": [{**raw, "rid": bytes([0, 3, 9])},            # the receiver itself
                      {**raw, "rid": bytes([4, 0, 9])},            # not ascending
                      {**raw, "rid": bytes([0, 4, 4])},            # twice
                      {**raw, "rid": bytes([0, 4, 255])},          # no such robot
                      {**raw, "rpos": struct.pack("<2d", 1e300, 0.0) + raw["rpos"][16:]}],
        "bad_shape": [{**raw, "rpos": raw["rpos"][:-16]}, {**raw, "rvel": raw["rvel"] + bytes(16)}],
        "not_finite": [{**raw, "rvel": nan + raw["rvel"][16:]}],
        "too_large": [{**raw, "rid": bytes(range(256))}],
        "bad_field": [{**raw, "rid": [0, 4, 9]}],
    }
    for kind, objs in cases.items():
        for obj in objs:
            assert _kind(decode_sensor, _repack(obj), expect_id=3) == kind, (kind, obj.get("rid"))
    # a frame that disagrees with the run's robot sensing
    assert _kind(decode_sensor, encode_sensor(**_sensor_args()), expect_robots=True) == "missing_field"
    assert _kind(decode_sensor, encode_sensor(**_sensor_args(), robots=_ROBOTS), expect_robots=False) == "bad_field"
    with pytest.raises(ValueError):
        encode_sensor(**_sensor_args(), robots=(np.array([4, 0]), np.zeros((2, 2)), np.zeros((2, 2))))
