import hashlib
import os
import stat

import pytest

from swarm.cli import main as cli_main
from swarm.keystore import KeyStore, KeyStoreError, key_path, load_key, load_keys, passphrase_key, write_keys
from swarm.mavlink import MavlinkEncoder, MavlinkParser

posix_only = pytest.mark.skipif(os.name != "posix", reason="file modes are POSIX")


def test_write_and_load(tmp_path):
    paths = write_keys(tmp_path / "keys", 3)
    assert [p.name for p in paths] == ["robot-0.key", "robot-1.key", "robot-2.key"]
    keys = load_keys(tmp_path / "keys", range(3))
    assert all(len(k) == 32 for k in keys.values()) and len(set(keys.values())) == 3
    store = KeyStore(tmp_path / "keys")
    assert store.key(1) == keys[1] and store.path(2) == paths[2]
    # the keys work for MAVLink signing
    enc = MavlinkEncoder(1, "robot", key=store.key(1))
    assert len(MavlinkParser(1, "robot", key=keys[1]).parse(enc.setpoint(1, [0, 0]))) == 1


@posix_only
def test_modes(tmp_path):
    old = os.umask(0)
    try:
        paths = write_keys(tmp_path / "k", 2)
    finally:
        os.umask(old)
    for p in paths:
        assert stat.S_IMODE(p.stat().st_mode) == 0o600
    assert stat.S_IMODE((tmp_path / "k").stat().st_mode) == 0o700


def test_refuses_to_overwrite(tmp_path):
    write_keys(tmp_path, 2)
    before = load_key(key_path(tmp_path, 0))
    with pytest.raises(KeyStoreError, match="--force"):
        write_keys(tmp_path, 2)
    write_keys(tmp_path, 2, overwrite=True)
    assert load_key(key_path(tmp_path, 0)) != before


def test_clear_errors(tmp_path):
    with pytest.raises(KeyStoreError, match="does not exist"):
        load_key(tmp_path / "robot-9.key")
    with pytest.raises(KeyStoreError, match="does not exist"):
        KeyStore(tmp_path / "nowhere")
    bad = tmp_path / "robot-0.key"
    for content in (b"", b"abc\n", b"zz" * 32 + b"\n", b"00" * 31, b"\xff" * 64, b"00" * 500):
        bad.write_bytes(content)
        os.chmod(bad, 0o600)
        with pytest.raises(KeyStoreError, match=str(bad)):
            load_key(bad)
    with pytest.raises(KeyStoreError):
        write_keys(tmp_path, 0)
    with pytest.raises(KeyStoreError):
        write_keys(tmp_path, 256)


@posix_only
def test_group_readable_key_refused(tmp_path):
    (path,) = write_keys(tmp_path, 1)
    os.chmod(path, 0o644)
    with pytest.raises(KeyStoreError, match="chmod 600"):
        load_key(path)


def test_cli(tmp_path, capsys):
    out = tmp_path / "keys"
    assert cli_main(["keys", "--agents", "4", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == [f"robot-{i}.key" for i in range(4)]
    assert "4 signing keys" in capsys.readouterr().out
    assert cli_main(["keys", "--agents", "4", "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert cli_main(["keys", "--agents", "4", "--out", str(out), "--force"]) == 0
    with pytest.raises(SystemExit):
        cli_main(["keys", "--agents", "0", "--out", str(out)])


def test_passphrase_key_is_mavproxys():
    """MAVProxy's `signing setup WORD`: key = sha256(WORD as ASCII)."""
    assert passphrase_key("correct-horse") == hashlib.sha256(b"correct-horse").digest()
    assert passphrase_key("a") != passphrase_key("b")
    for bad, why in (("", "empty"), ("two words", "whitespace"), ("tab\there", "whitespace"),
                     ("gr\u00fcezi", "non-ASCII")):
        with pytest.raises(KeyStoreError, match=why):
            passphrase_key(bad)


def test_write_keys_from_a_passphrase(tmp_path):
    write_keys(tmp_path / "same", 3, passphrase="swarm")
    assert load_keys(tmp_path / "same", range(3)) == {r: hashlib.sha256(b"swarm").digest() for r in range(3)}
    write_keys(tmp_path / "each", 3, passphrase="r{id}-x")
    keys = load_keys(tmp_path / "each", range(3))
    assert keys == {r: hashlib.sha256(f"r{r}-x".encode()).digest() for r in range(3)}
    with pytest.raises(KeyStoreError, match="whitespace"):
        write_keys(tmp_path / "bad", 2, passphrase="not one word")
    assert not (tmp_path / "bad").exists()  # refused before anything was written


def test_cli_passphrase(tmp_path, capsys):
    out = tmp_path / "keys"
    assert cli_main(["keys", "--agents", "2", "--out", str(out), "--passphrase", "hunter2"]) == 0
    assert "2 signing keys" in capsys.readouterr().out
    assert load_key(key_path(out, 1)) == hashlib.sha256(b"hunter2").digest()
    assert cli_main(["keys", "--agents", "2", "--out", str(tmp_path / "k2"), "--passphrase", "\u00e9t\u00e9"]) == 2
    assert "non-ASCII" in capsys.readouterr().err
