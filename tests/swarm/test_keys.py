import numpy as np
import pytest

from swarm.keys import MAX_ROBOT_ID, KeyExprError, Keys, ParsedKey, check_robot_id, check_run_id


@pytest.fixture
def k():
    return Keys("run-1")


def test_builders_live_under_the_run_prefix(k):
    assert k.mavlink_up(3) == "swarm/run-1/robot/3/mavlink/up"
    assert k.mavlink_down(3) == "swarm/run-1/robot/3/mavlink/down"
    assert k.sensor(0) == "swarm/run-1/robot/0/sensor"
    assert k.radio_tx(12) == "swarm/run-1/radio/tx/12"
    assert k.radio_rx(12) == "swarm/run-1/radio/rx/12"
    assert k.alive(7) == "swarm/run-1/alive/7"
    assert k.alive_service("sim") == "swarm/run-1/alive/sim"
    assert k.ctl("faults") == "swarm/run-1/ctl/faults"
    assert k.ctl("faults", "state") == "swarm/run-1/ctl/faults/state"
    assert k.all_ctl == "swarm/run-1/ctl/**"
    assert k.all_mavlink_up == "swarm/run-1/robot/*/mavlink/up"
    assert k.all_alive == "swarm/run-1/alive/*"
    assert k.sensor(np.int64(4)) == "swarm/run-1/robot/4/sensor"


@pytest.mark.parametrize("robot", [0, 1, 9, 10, 99, 100, MAX_ROBOT_ID])
def test_parse_inverts_every_builder(k, robot):
    for kind, build in [("mavlink_up", k.mavlink_up), ("mavlink_down", k.mavlink_down), ("sensor", k.sensor),
                        ("radio_tx", k.radio_tx), ("radio_rx", k.radio_rx), ("alive", k.alive)]:
        key = build(robot)
        assert k.parse(key) == ParsedKey(kind, robot)
        assert k.robot_of(key, kind) == robot


def test_parse_ctl_and_services(k):
    assert k.parse("swarm/run-1/ctl/faults") == ParsedKey("ctl", None, "faults")
    assert k.parse("swarm/run-1/ctl/faults/state") == ParsedKey("ctl", None, "faults/state")
    assert k.parse("swarm/run-1/alive/radio") == ParsedKey("alive", None, "radio")


@pytest.mark.parametrize("key", [
    "swarm/other/robot/1/sensor",          # another run
    "swarm/run-1/robot/01/sensor",         # non-canonical id
    "swarm/run-1/robot/-1/sensor",
    "swarm/run-1/robot/+1/sensor",
    "swarm/run-1/robot/255/sensor",        # beyond MAX_ROBOT_ID
    "swarm/run-1/robot/1000/sensor",
    "swarm/run-1/robot/x/sensor",
    "swarm/run-1/robot/*/sensor",          # a wildcard is not a concrete key
    "swarm/run-1/robot/1/sensor/extra",
    "swarm/run-1/robot/1/mavlink",
    "swarm/run-1/robot/1/mavlink/sideways",
    "swarm/run-1/radio/tx",
    "swarm/run-1/radio/xx/1",
    "swarm/run-1/radio/tx/1/2",
    "swarm/run-1/alive/1/2",
    "swarm/run-1/alive/ghost",
    "swarm/run-1/ctl",
    "swarm/run-1/ctl/**",
    "swarm/run-1/ctl//x",
    "swarm/run-1/",
    "swarm/run-1/unknown/1",
    "",
])
def test_parse_rejects_malformed(k, key):
    with pytest.raises(KeyExprError) as info:
        k.parse(key)
    assert info.value.kind == "bad_key"


def test_robot_of_checks_kind(k):
    with pytest.raises(KeyExprError):
        k.robot_of(k.sensor(1), "radio_tx")
    with pytest.raises(KeyExprError):
        k.robot_of(k.ctl("run"), "ctl")


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "$x", "x" * 65, "-lead", "a b", None, 3])
def test_bad_run_ids(bad):
    with pytest.raises(KeyExprError):
        check_run_id(bad)
    with pytest.raises(KeyExprError):
        Keys(bad)


@pytest.mark.parametrize("bad", [-1, MAX_ROBOT_ID + 1, 1.0, "1", True, None])
def test_bad_robot_ids(k, bad):
    with pytest.raises(KeyExprError):
        check_robot_id(bad)
    with pytest.raises(KeyExprError):
        k.sensor(bad)


def test_bad_ctl_names(k):
    for bad in ["", "a/b", "*", "**", "$x"]:
        with pytest.raises(KeyExprError):
            k.ctl(bad)
    with pytest.raises(KeyExprError):
        k.alive_service("robot")


def test_keys_are_valid_zenoh_key_expressions(k):
    import zenoh
    for key in [k.sensor(1), k.mavlink_up(2), k.radio_rx(3), k.ctl("faults"), k.alive(4), k.all_ctl,
                k.all_sensor, k.all_alive, k.everything]:
        assert str(zenoh.KeyExpr(key)) == key
    assert zenoh.KeyExpr(k.all_sensor).includes(k.sensor(9))
    assert not zenoh.KeyExpr(k.all_sensor).includes(Keys("run-2").sensor(9))
