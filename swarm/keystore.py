"""Per-robot MAVLink 2 signing keys on disk.

Layout: ``DIR/robot-<id>.key`` holds robot ``id``'s 32-byte key as 64 lowercase hex digits
and a newline; files are mode 0600 in a 0700 directory.  The sim loads every robot's key, an
agent only its own, so one agent process never needs another robot's key file (mount only
``robot-<id>.key`` into robot ``id``'s container).

Loading refuses, with a message naming the file and the fix: a missing file, a file that group
or others may read or write (POSIX only), and content that is not exactly 64 hex digits.

Keys are random (:func:`write_keys`), or derived from a passphrase (``passphrase=``) exactly as
MAVProxy's ``signing setup PASSPHRASE`` derives its key: SHA-256 of the passphrase's ASCII
bytes (:func:`passphrase_key`), so a ground station or a second host gets the same key from
the same words without copying a file.  One passphrase gives every robot the same key; then
any robot's process holds the key to sign as another, and only the system-id check tells
them apart.  A passphrase with ``{id}`` in it is a template, ``{id}`` replaced by each robot's
id, so each robot gets a key of its own (``signing setup robot3-secret`` for robot 3).
"""

from __future__ import annotations

import hashlib
import os
import re
import secrets
import stat
from collections.abc import Iterable
from pathlib import Path

from .keys import MAX_ROBOT_ID, check_robot_id

__all__ = ["write_private_text", "KEY_BYTES", "KeyStoreError", "key_path", "passphrase_key", "write_keys", "load_key", "load_keys",
           "KeyStore"]

KEY_BYTES = 32
_HEX = re.compile(r"[0-9a-fA-F]{64}\Z")

PathLike = str | os.PathLike


class KeyStoreError(Exception):
    """A key file that cannot be made or used; the message says which and why."""


def write_private_text(path: Path, text: str) -> None:
    """Replace ``path`` with ``text``, readable by its owner only (mode 0600 from the first
    byte, whatever the umask), atomically: a reader sees the old file or the whole new one.
    A stale temporary file is removed first, so the new one is always created with 0600
    (``O_EXCL``) rather than reused with whatever mode it had."""
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    tmp.unlink(missing_ok=True)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.chmod(tmp, 0o600)  # whatever the umask did
    os.replace(tmp, path)


def key_path(directory: PathLike, robot: int) -> Path:
    return Path(directory) / f"robot-{check_robot_id(robot)}.key"


def passphrase_key(passphrase: str) -> bytes:
    """The 32-byte MAVLink 2 signing key of ``passphrase``: ``sha256(passphrase.encode("ascii"))``,
    as MAVProxy's ``signing setup`` / ``signing key`` make it.

    Refused (:class:`KeyStoreError`): an empty passphrase, one with non-ASCII characters
    (MAVProxy encodes as ASCII, so it could never derive the key) and one with whitespace
    (MAVProxy's command line splits on it and would hash only the first word).
    """
    if not isinstance(passphrase, str) or not passphrase:
        raise KeyStoreError("the signing passphrase is empty")
    if any(c.isspace() for c in passphrase):
        raise KeyStoreError("the signing passphrase has whitespace; MAVProxy's `signing setup` takes one word")
    try:
        raw = passphrase.encode("ascii")
    except UnicodeEncodeError:
        raise KeyStoreError("the signing passphrase has non-ASCII characters; MAVProxy derives keys "
                            "from ASCII passphrases only") from None
    return hashlib.sha256(raw).digest()


def write_keys(directory: PathLike, agents: int, overwrite: bool = False,
               passphrase: str | None = None) -> list[Path]:
    """Make keys for robots ``0..agents-1`` in ``directory`` (created 0700): random ones, or
    ``passphrase_key`` of ``passphrase`` (with ``{id}`` replaced by each robot's id).

    Refuses to replace an existing key file unless ``overwrite``.
    """
    if not 1 <= agents <= MAX_ROBOT_ID + 1:
        raise KeyStoreError(f"--agents must be in 1..{MAX_ROBOT_ID + 1}, got {agents}")
    keys = None if passphrase is None else [passphrase_key(passphrase.replace("{id}", str(r))) for r in range(agents)]
    directory = Path(directory)
    try:
        directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError as exc:
        raise KeyStoreError(f"cannot create key directory {directory}: {exc.strerror or exc}") from None
    if not directory.is_dir():
        raise KeyStoreError(f"{directory} is not a directory")
    paths = [key_path(directory, r) for r in range(agents)]
    if not overwrite:
        existing = [p for p in paths if p.exists()]
        if existing:
            raise KeyStoreError(f"{existing[0]} already exists ({len(existing)} key files would be replaced); "
                                f"use --force to replace them")
    for r, path in enumerate(paths):
        text = (secrets.token_bytes(KEY_BYTES) if keys is None else keys[r]).hex() + "\n"
        try:
            write_private_text(path, text)
        except OSError as exc:
            raise KeyStoreError(f"cannot write key file {path}: {exc.strerror or exc}") from None
    return paths


def load_key(path: PathLike) -> bytes:
    """The 32-byte key in ``path``; :class:`KeyStoreError` with a clear reason otherwise."""
    path = Path(path)
    try:
        st = path.stat()
    except FileNotFoundError:
        raise KeyStoreError(f"key file {path} does not exist (make keys with `swarm keys --agents N --out DIR`)") from None
    except OSError as exc:
        raise KeyStoreError(f"cannot read key file {path}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise KeyStoreError(f"key file {path} is not a regular file")
    if os.name == "posix" and st.st_mode & 0o077:
        raise KeyStoreError(f"key file {path} is accessible by group/others (mode {stat.S_IMODE(st.st_mode):04o}); "
                            f"run `chmod 600 {path}`")
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise KeyStoreError(f"cannot read key file {path}: {exc.strerror or exc}") from None
    if len(raw) > 256:
        raise KeyStoreError(f"key file {path} is {len(raw)} bytes; expected 64 hex digits")
    try:
        text = raw.decode("ascii").strip()
    except UnicodeDecodeError:
        text = ""
    if not _HEX.match(text):
        raise KeyStoreError(f"key file {path} does not hold a key (expected {2 * KEY_BYTES} hex digits)")
    return bytes.fromhex(text)


def load_keys(directory: PathLike, robots: Iterable[int]) -> dict[int, bytes]:
    """Keys of ``robots`` from ``directory`` (the sim's view: all robots)."""
    return {int(r): load_key(key_path(directory, r)) for r in robots}


class KeyStore:
    """A key directory, read lazily: ``KeyStore(dir).key(3)``."""

    def __init__(self, directory: PathLike) -> None:
        self.directory = Path(directory)
        if not self.directory.is_dir():
            raise KeyStoreError(f"key directory {self.directory} does not exist "
                                f"(make keys with `swarm keys --agents N --out {self.directory}`)")
        self._cache: dict[int, bytes] = {}

    def path(self, robot: int) -> Path:
        return key_path(self.directory, robot)

    def key(self, robot: int) -> bytes:
        robot = check_robot_id(robot)
        if robot not in self._cache:
            self._cache[robot] = load_key(self.path(robot))
        return self._cache[robot]

    def keys(self, robots: Iterable[int]) -> dict[int, bytes]:
        return {int(r): self.key(r) for r in robots}
