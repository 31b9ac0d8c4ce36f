"""MQTT broker credentials for a compose run: the mosquitto files and the telemetry's login.

A compose run's broker (``eclipse-mosquitto``) takes no anonymous clients.  The ``setup``
service writes, once per run volume (kept when already there, so a broker that has loaded them
and a telemetry bridge that holds them keep agreeing):

=====================================  ========================================================
``BROKER_DIR/mosquitto.conf``          one listener, ``allow_anonymous false``, the two files
                                       below, no persistence, log to stdout
``BROKER_DIR/passwd``                  mosquitto's password file (salted SHA-512, ``$6$``)
``BROKER_DIR/acl``                     ``telemetry`` may read and write ``swarm/#``;
                                       ``viewer`` may read ``swarm/#`` and ``$SYS/#``
``BROKER_DIR/viewer.auth``             ``viewer:PASSWORD``: the broker's healthcheck and anyone
                                       watching the run (``docker compose exec mosquitto cat``)
``KEYS_DIR/mqtt-telemetry.auth``       ``telemetry:PASSWORD``: ``swarm telemetry --mqtt-auth``
=====================================  ========================================================

Every file is mode 0600: the broker runs as the same uid as the project image (1000), so
mosquitto reads them without its world-readable warnings.  The passwords are 32 random bytes
(hex), so the password file's hash needs no key stretching; ``$6$`` is read by every
mosquitto release (1.4 to 2.x), unlike the iteration-count field of ``$7$``.
"""

from __future__ import annotations

import base64
import hashlib
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

from .keystore import write_private_text

__all__ = ["TELEMETRY_USER", "VIEWER_USER", "TELEMETRY_AUTH_FILE", "VIEWER_AUTH_FILE", "BrokerFiles",
           "mosquitto_hash", "mosquitto_check", "mosquitto_conf", "read_auth_file", "write_broker_files"]

TELEMETRY_USER = "telemetry"
VIEWER_USER = "viewer"
TELEMETRY_AUTH_FILE = "mqtt-telemetry.auth"
VIEWER_AUTH_FILE = "viewer.auth"
_SALT_BYTES = 12  # mosquitto's salt length (it refuses others)


@dataclass(frozen=True)
class BrokerFiles:
    """Where :func:`write_broker_files` put everything."""

    conf: Path
    passwd: Path
    acl: Path
    viewer_auth: Path
    telemetry_auth: Path


def mosquitto_hash(password: str, salt: bytes | None = None) -> str:
    """A password-file entry's hash as mosquitto writes it: ``$6$`` base64(salt) ``$``
    base64(SHA-512(password || salt))."""
    salt = secrets.token_bytes(_SALT_BYTES) if salt is None else bytes(salt)
    if len(salt) != _SALT_BYTES:
        raise ValueError(f"a mosquitto salt is {_SALT_BYTES} bytes, got {len(salt)}")
    digest = hashlib.sha512(password.encode() + salt).digest()
    return f"$6${base64.b64encode(salt).decode()}${base64.b64encode(digest).decode()}"


def mosquitto_check(password: str, entry: str) -> bool:
    """Whether ``password`` matches a ``$6$`` hash of :func:`mosquitto_hash`."""
    parts = entry.split("$")
    if len(parts) != 4 or parts[1] != "6":
        return False
    try:
        salt = base64.b64decode(parts[2], validate=True)
    except ValueError:
        return False
    return len(salt) == _SALT_BYTES and secrets.compare_digest(mosquitto_hash(password, salt), entry)


def mosquitto_conf(config_dir: str = "/mosquitto/config", port: int = 1883) -> str:
    """``mosquitto.conf`` of a compose run's broker, its files in ``config_dir``."""
    return (
        "# Written by `swarm compose`'s setup service (swarm/broker.py): no anonymous clients.\n"
        f"listener {int(port)}\n"
        "allow_anonymous false\n"
        f"password_file {config_dir}/passwd\n"
        f"acl_file {config_dir}/acl\n"
        "persistence false\n"
        "log_dest stdout\n"
    )


def _acl(prefix: str) -> str:
    return (f"user {TELEMETRY_USER}\ntopic readwrite {prefix}/#\n\n"
            f"user {VIEWER_USER}\ntopic read {prefix}/#\ntopic read $SYS/#\n")


def read_auth_file(path: str | os.PathLike) -> tuple[str, str]:
    """``(user, password)`` from a ``USER:PASSWORD`` file (one line); ``ValueError`` naming the
    file and what is wrong with it."""
    p = Path(path)
    try:
        text = p.read_text().strip()
    except OSError as exc:
        raise ValueError(f"cannot read MQTT credentials {p}: {exc.strerror or exc}") from None
    user, sep, password = text.partition(":")
    if not sep or not user or not password or "\n" in text:
        raise ValueError(f"MQTT credentials {p}: expected one line USER:PASSWORD")
    return user, password


def _password(path: Path, user: str) -> str:
    """The password kept in ``path`` for ``user``, or a fresh one (when missing or unusable)."""
    try:
        found, password = read_auth_file(path)
    except ValueError:
        return secrets.token_hex(32)
    return password if found == user else secrets.token_hex(32)


def write_broker_files(broker_dir: str | os.PathLike, keys_dir: str | os.PathLike, prefix: str = "swarm",
                       config_dir: str = "/mosquitto/config", port: int = 1883) -> BrokerFiles:
    """Write (or keep) the broker's files into ``broker_dir`` and the telemetry's login into
    ``keys_dir``; ``config_dir`` is where the broker's container sees ``broker_dir``."""
    broker, keys = Path(broker_dir), Path(keys_dir)
    broker.mkdir(parents=True, exist_ok=True)
    keys.mkdir(mode=0o700, parents=True, exist_ok=True)
    files = BrokerFiles(conf=broker / "mosquitto.conf", passwd=broker / "passwd", acl=broker / "acl",
                        viewer_auth=broker / VIEWER_AUTH_FILE, telemetry_auth=keys / TELEMETRY_AUTH_FILE)
    logins = {TELEMETRY_USER: _password(files.telemetry_auth, TELEMETRY_USER),
              VIEWER_USER: _password(files.viewer_auth, VIEWER_USER)}
    write_private_text(files.telemetry_auth, f"{TELEMETRY_USER}:{logins[TELEMETRY_USER]}\n")
    write_private_text(files.viewer_auth, f"{VIEWER_USER}:{logins[VIEWER_USER]}\n")
    write_private_text(files.passwd, "".join(f"{u}:{mosquitto_hash(p)}\n" for u, p in logins.items()))
    write_private_text(files.acl, _acl(prefix))
    write_private_text(files.conf, mosquitto_conf(config_dir, port))
    return files
