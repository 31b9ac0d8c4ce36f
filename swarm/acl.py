"""Zenoh authentication and access control for the distributed runtime.

What this module builds
    * **Credentials** (zenoh ``transport/auth/usrpwd``): robot ``k`` is user ``robot-k`` with a
      password *derived* from its MAVLink signing key (``HMAC-SHA256(key, "swarm zenoh usrpwd
      v1")``, hex), so an agent needs nothing but its own ``robot-k.key`` (the password does not
      reveal the key).  The service roles (``sim``, ``radio``, ``telemetry``, ``launcher``; the
      ``swarm faults`` CLI uses ``launcher``) derive theirs from one more key file beside the
      robots' keys, ``services.key`` (same format and mode 0600, made by
      :func:`ensure_service_secret`).
    * **The dictionary** every *listening* process checks connecting sessions against
      (``user:password`` lines, mode 0600): :func:`write_dictionary`.
    * **The ACL** (zenoh ``access_control``, ``default_permission: "deny"``): :func:`acl_section`.
      Per subject (matched by authenticated user name), ingress = what that process may send to
      the listener, egress = what the listener may send to it:

      ============  ===================================================================
      robot k       put ``robot/k/mavlink/up``, ``radio/tx/k``; liveliness token
                    ``alive/k``; subscribe ``robot/k/sensor``, ``robot/k/mavlink/down``,
                    ``radio/rx/k``, ``ctl/run``; liveliness-subscribe ``alive/sim``,
                    ``alive/radio``.  Egress: data on those four keys only; declarations
                    (subscribers, queryables, tokens) anywhere in the run (its publishers'
                    matching status needs the sim's and radio's subscribers).
      sim, radio    trusted services: everything under ``swarm/<run>/``, both ways.
      telemetry     read-only: subscribe / query / liveliness anywhere in the run, token
                    ``alive/telemetry``; no put.
      launcher      put ``ctl/run`` and ``ctl/faults``, query ``ctl/faults/state``,
                    subscribe / liveliness anywhere in the run, token ``alive/launcher``.
      ============  ===================================================================

      Nothing outside ``swarm/<run>/`` is allowed to anyone on a face (the local session's own
      publications and subscriptions are not subject to the ACL: zenoh filters faces only).

How it is applied (:func:`secure_config`)
    *Listeners* (every process that others dial: the sim and the radio today) get the
    dictionary, the ACL and their own credentials; *connectors* (agents, telemetry, the
    launcher, ``swarm faults``) get their own credentials, and in peer mode **no listen
    endpoint** (``listen/endpoints = []``), because an unprotected listener is a way around
    the hubs (below).  In client mode nothing but the router listens anyway.

    The link between the two listeners: the radio dials the sim.  usrpwd authenticates the
    *dialler* to the *acceptor* only, so the sim knows that face as user ``radio``, but the
    radio learns no user name for its face to the sim.  Each listener therefore takes a fixed
    zenoh id (:func:`service_zid`, derived from the run id) and trusts the other listener's id
    as a service (subject ``service-links``, by ``zids``).

Wiring into the runtime (``swarm run --runtime distributed --secure``, peer mode only)
    The launcher writes ``DIR/keys/services.key`` and ``DIR/keys/zenoh-users.txt`` beside the
    robots' keys and passes ``--secure`` to every node (:func:`swarm.launcher.node_commands`);
    each node builds its config with :func:`swarm.nodes.common.node_config` (role ``sim``,
    ``radio``, or ``agent`` with its id; gossip forced off).  The launcher's progress watcher,
    ``swarm faults`` (role ``launcher``) and ``swarm telemetry`` (role ``telemetry``) join with
    :func:`connector_config`; ``endpoints.json`` says ``"secure": true`` so the CLIs pick it up.
    ``--secure`` with ``--zenoh-mode client`` is refused (one line): a router would have to hold
    the ACL.  For the same reason ``swarm compose --secure`` (:mod:`swarm.compose`) writes a
    compose file without the router: the containers take the launcher's peer topology (the sim
    and the radio listen, the radio dials the sim, the agents and the telemetry dial both) and
    every node gets ``--secure``.  The committed ``compose.yaml`` is the plain variant (client
    mode, a stock router).

What is enforced (tested in ``tests/swarm/test_acl.py`` with real sessions over TCP loopback,
zenoh-python 1.10.2, a peer hub, robots as peers and as clients of it, one robot in its own
OS process; and end to end in ``tests/swarm/test_secure.py``: a secure run attacked by a
rogue process holding robot 1's key only, and ``tests/swarm/test_netns.py`` across network
namespaces)
    * Authentication: a session without credentials or with a wrong password gets no link to a
      listener (client mode: ``zenoh.open`` raises; peer mode: ``zenoh.open`` returns, the
      link is refused and retried, nothing it puts arrives).  zenoh's usrpwd is two-sided: a
      session *with* credentials links only to listeners that have usrpwd too, and a process
      with a credential but no dictionary (an agent) accepts no incoming session at all.
    * ACL at the listener: robot 1 (authenticated as ``robot-1``) putting on
      ``robot/0/mavlink/up``, ``robot/2/mavlink/up``, ``radio/tx/0``, ``robot/0/sensor``,
      ``ctl/faults`` or ``ctl/run`` is dropped at the listener's ingress: its own subscribers
      and everyone behind it never see it; robot 1's ``alive/0`` token is not propagated; its
      subscription to ``robot/0/sensor`` receives nothing.  Robot 0's own traffic flows and its
      publishers' matching status sees the hub's subscribers.

What is NOT enforced
    * **Links that bypass a listener holding the ACL.**  Zenoh applies the ACL only on the
      faces of the process that holds it.  A peer that listens *without* usrpwd (a process
      started without :func:`secure_config`, an outside ``--connect`` extra, a router) accepts
      anonymous sessions, and robot 1's process can open one to it directly and be heard on
      robot 0's keys (tested).  So every process that listens must get :func:`apply_listener`
      (the sim *and* the radio) and everything else :func:`apply_connector` (which also drops
      its listen endpoint in peer mode: defence in depth, since with a credential and no
      dictionary it would refuse everyone anyway).  In client mode (robots clients of a
      router) a client links to its router only; the router must hold the ACL.
    * Gossip and multicast scouting must stay off (the nodes turn gossip off).
    * **The radio's trust in the sim is by zenoh id, which is public** (every peer of the sim
      learns it).  While the radio's link to the sim is up, zenoh refuses a second transport
      with the same id, so a session claiming the sim's id is not linked (tested); but a
      process holding *any* valid credential (a robot's) that dials the radio claiming the
      sim's id *before* the radio has linked to the sim, or while that link is down, is a
      service to the radio (tested, ``test_secure.py``: the documented window).  The launcher
      starts the agents only after the sim and the radio are up, which narrows the window at
      start-up; it does not close it.
    * Content: whatever a subject may put, it may put with *any content*: robot k may publish a
      well-formed but false setpoint or share message on its own keys.  Content checks stay with
      the receivers: MAVLink 2 signatures with robot k's key on ``mavlink/up`` (the sim rejects
      frames of another system id, unsigned, wrongly signed or replayed), ``expect_id`` in the
      msgpack decoders (the id in the message must be the id in the key).
    * The services (sim, radio) are trusted completely; whoever holds ``services.key`` or a
      robot key *is* that identity.  usrpwd is a challenge-response at link setup, but the link
      itself is not encrypted (use ``tls/`` endpoints across hosts), and the dictionary holds the
      passwords in clear (mode 0600, in the 0700 key directory, beside the keys it derives from).
    * The ACL is fixed when a session opens (zenoh cannot change it at run time): a run's team
      size and run id are baked in.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import secrets
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .errors import UsageError
from .keys import CTL_FAULTS, CTL_RUN, SERVICE_ROLES, Keys, check_robot_id
from .keystore import KeyStoreError, key_path, load_key, write_private_text

__all__ = [
    "ROLES",
    "SERVICE_SECRET_FILE",
    "DICTIONARY_FILE",
    "Credential",
    "robot_user",
    "derive_password",
    "robot_credential",
    "service_credential",
    "ensure_service_secret",
    "load_service_secret",
    "load_credential",
    "all_credentials",
    "write_dictionary",
    "acl_section",
    "apply_listener",
    "apply_connector",
    "secure_config",
    "connector_config",
    "service_zid",
    "LISTENER_ROLES",
]

ROLES = ("agent",) + tuple(SERVICE_ROLES)
LISTENER_ROLES = ("sim", "radio")
"""Roles whose processes others dial (they check credentials and hold the ACL)."""
SERVICE_SECRET_FILE = "services.key"
DICTIONARY_FILE = "zenoh-users.txt"
_CONTEXT = b"swarm zenoh usrpwd v1"

PathLike = str | os.PathLike


@dataclass(frozen=True)
class Credential:
    """One zenoh ``usrpwd`` identity."""

    user: str
    password: str

    def __repr__(self) -> str:  # never print the password
        return f"Credential({self.user!r}, password=***)"


def robot_user(robot: int) -> str:
    return f"robot-{check_robot_id(robot)}"


def derive_password(secret: bytes, label: str) -> str:
    """``HMAC-SHA256(secret, context | label)`` as 64 hex digits (one-way: reveals no key)."""
    if len(secret) < 16:
        raise ValueError("a credential secret needs at least 16 bytes")
    return hmac.new(bytes(secret), _CONTEXT + b"|" + label.encode(), hashlib.sha256).hexdigest()


def robot_credential(robot: int, key: bytes) -> Credential:
    """Robot ``robot``'s credential from its 32-byte MAVLink signing key."""
    user = robot_user(robot)
    return Credential(user, derive_password(key, user))


def service_credential(role: str, secret: bytes) -> Credential:
    if role not in SERVICE_ROLES:
        raise ValueError(f"unknown service role {role!r} (known: {', '.join(SERVICE_ROLES)})")
    return Credential(role, derive_password(secret, role))


def ensure_service_secret(keys_dir: PathLike) -> Path:
    """``keys_dir/services.key`` (32 random bytes, 64 hex digits, mode 0600), made if missing."""
    directory = Path(keys_dir)
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    path = directory / SERVICE_SECRET_FILE
    if path.exists():
        load_key(path)  # validates content and mode
        return path
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(secrets.token_bytes(32).hex() + "\n")
    os.chmod(tmp, 0o600)
    try:
        os.link(tmp, path)  # no overwrite: a concurrent maker wins, both then read the same file
    except FileExistsError:
        pass
    finally:
        tmp.unlink()
    return path


def load_service_secret(keys_dir: PathLike) -> bytes:
    path = Path(keys_dir) / SERVICE_SECRET_FILE
    try:
        return load_key(path)
    except KeyStoreError as exc:
        raise KeyStoreError(f"{exc} (the service secret: swarm.acl.ensure_service_secret({str(keys_dir)!r}) makes it)") from None


def load_credential(keys_dir: PathLike, role: str, robot: int | None = None) -> Credential:
    """The credential of one process: ``role="agent"`` with ``robot``, or a service role."""
    if role == "agent":
        if robot is None:
            raise ValueError("an agent's credential needs its robot id")
        return robot_credential(robot, load_key(key_path(keys_dir, robot)))
    return service_credential(role, load_service_secret(keys_dir))


def all_credentials(keys_dir: PathLike, n_robots: int) -> list[Credential]:
    """Every identity of a run of ``n_robots`` (the listeners' view)."""
    secret = load_service_secret(keys_dir)
    out = [robot_credential(r, load_key(key_path(keys_dir, r))) for r in range(n_robots)]
    out += [service_credential(role, secret) for role in SERVICE_ROLES]
    return out


def write_dictionary(keys_dir: PathLike, n_robots: int, path: PathLike | None = None) -> Path:
    """The usrpwd dictionary of a run (``user:password`` per line, mode 0600); returns its path
    (default ``keys_dir/zenoh-users.txt``).  Makes the service secret when missing."""
    ensure_service_secret(keys_dir)
    path = Path(path) if path is not None else Path(keys_dir) / DICTIONARY_FILE
    write_private_text(path, "".join(f"{c.user}:{c.password}\n" for c in all_credentials(keys_dir, n_robots)))
    return path


# --------------------------------------------------------------------------------------------
# the ACL

_DECLS = ["declare_subscriber", "declare_queryable", "liveliness_token", "declare_liveliness_subscriber"]
_ALL_MSGS = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
             "declare_liveliness_subscriber", "liveliness_query"]


def _rule(rid: str, flow: str, messages: Iterable[str], key_exprs: Iterable[str]) -> dict:
    return {"id": rid, "permission": "allow", "flows": [flow], "messages": list(messages), "key_exprs": list(key_exprs)}


def service_zid(run_id: str, role: str) -> str:
    """The zenoh id a listening service of run ``run_id`` takes (32 hex digits, public:
    anyone linked to it learns it).  The other listener's ACL names it (:func:`acl_section`
    ``trusted_zids``): usrpwd tells only the *accepting* side who dialled, so the radio, which
    dials the sim, cannot know the sim by user name."""
    if role not in LISTENER_ROLES:
        raise ValueError(f"only listeners ({', '.join(LISTENER_ROLES)}) have a fixed zid, not {role!r}")
    digest = hashlib.sha256(f"swarm zenoh zid v1|{Keys(run_id).run_id}|{role}".encode()).hexdigest()
    return "5" + digest[1:32]  # a non-zero leading digit: the zid's canonical text is these 32 digits


def acl_section(run_id: str, n_robots: int, trusted_zids: Iterable[str] = ()) -> dict[str, Any]:
    """The ``access_control`` section a listener of run ``run_id`` holds (see the module doc).
    ``trusted_zids``: zenoh ids treated as a service whatever their user name (the listener
    this one dials: the sim, for the radio)."""
    k = Keys(run_id)
    if not 1 <= n_robots <= 255:
        raise ValueError(f"n_robots must be in 1..255, got {n_robots}")
    everything = k.everything
    rules: list[dict] = []
    subjects: list[dict] = []
    policies: list[dict] = []
    for r in range(n_robots):
        inputs = [k.sensor(r), k.mavlink_down(r), k.radio_rx(r), k.ctl(CTL_RUN)]
        watched = [k.alive_service("sim"), k.alive_service("radio")]
        own = [
            _rule(f"robot{r}-put", "ingress", ["put"], [k.mavlink_up(r), k.radio_tx(r)]),
            _rule(f"robot{r}-token", "ingress", ["liveliness_token"], [k.alive(r)]),
            _rule(f"robot{r}-sub", "ingress", ["declare_subscriber"], inputs),
            _rule(f"robot{r}-watch", "ingress", ["declare_liveliness_subscriber", "liveliness_query"], watched),
            _rule(f"robot{r}-data-out", "egress", ["put"], inputs),
            _rule(f"robot{r}-decl-out", "egress", _DECLS, [everything]),
        ]
        rules += own
        subjects.append({"id": f"robot{r}", "usernames": [robot_user(r)]})
        policies.append({"id": f"robot{r}", "rules": [x["id"] for x in own], "subjects": [f"robot{r}"]})
    trusted = [_rule("service-in", "ingress", _ALL_MSGS, [everything]),
               _rule("service-out", "egress", _ALL_MSGS, [everything])]
    rules += trusted
    subjects.append({"id": "services", "usernames": ["sim", "radio"]})
    service_subjects = ["services"]
    zids = [str(z) for z in trusted_zids]
    if zids:
        subjects.append({"id": "service-links", "zids": zids})
        service_subjects.append("service-links")
    policies.append({"id": "services", "rules": [x["id"] for x in trusted], "subjects": service_subjects})
    observe = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "query"]
    telemetry = [
        _rule("telemetry-in", "ingress", observe, [everything]),
        _rule("telemetry-token", "ingress", ["liveliness_token"], [k.alive_service("telemetry")]),
        _rule("observer-out", "egress", ["put", "delete", "reply"] + _DECLS, [everything]),
    ]
    launcher = [
        _rule("launcher-in", "ingress", observe, [everything]),
        _rule("launcher-token", "ingress", ["liveliness_token"], [k.alive_service("launcher")]),
        _rule("launcher-put", "ingress", ["put"], [k.ctl(CTL_RUN), k.ctl(CTL_FAULTS)]),
    ]
    rules += telemetry + launcher
    subjects.append({"id": "telemetry", "usernames": ["telemetry"]})
    subjects.append({"id": "launcher", "usernames": ["launcher"]})
    policies.append({"id": "telemetry", "rules": [x["id"] for x in telemetry], "subjects": ["telemetry"]})
    policies.append({"id": "launcher", "rules": [x["id"] for x in launcher] + ["observer-out"],
                     "subjects": ["launcher"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


# --------------------------------------------------------------------------------------------
# applying it to a zenoh config


def _set_credential(cfg, cred: Credential) -> None:
    cfg.insert_json5("transport/auth/usrpwd/user", json.dumps(cred.user))
    cfg.insert_json5("transport/auth/usrpwd/password", json.dumps(cred.password))


def apply_listener(cfg, keys_dir: PathLike, run_id: str, n_robots: int, role: str = "sim",
                   dictionary: PathLike | None = None):
    """Make ``cfg`` (a :class:`zenoh.Config`) a protected listener: its own credential, the
    usrpwd dictionary (written when ``dictionary`` is None), the ACL.  The sim and the radio
    also take their fixed :func:`service_zid` and trust the other one's (the radio dials the
    sim: on that link only the sim learns a user name).  Returns ``cfg``."""
    if role not in SERVICE_ROLES:
        raise ValueError(f"a listener is a service ({', '.join(SERVICE_ROLES)}), not {role!r}")
    path = Path(dictionary) if dictionary is not None else write_dictionary(keys_dir, n_robots)
    _set_credential(cfg, load_credential(keys_dir, role))
    cfg.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(Path(path).resolve())))
    trusted: list[str] = []
    if role in LISTENER_ROLES:
        cfg.insert_json5("id", json.dumps(service_zid(run_id, role)))
        trusted = [service_zid(run_id, other) for other in LISTENER_ROLES if other != role]
    cfg.insert_json5("access_control", json.dumps(acl_section(run_id, n_robots, trusted)))
    return cfg


def apply_connector(cfg, keys_dir: PathLike, role: str, robot: int | None = None):
    """Give ``cfg`` the credential of ``role`` (``"agent"`` with ``robot``); in peer mode also
    stop it listening (an unprotected listener would bypass the hubs' ACL).  Returns ``cfg``."""
    _set_credential(cfg, load_credential(keys_dir, role, robot))
    try:
        mode = json.loads(cfg.get_json("mode"))
    except Exception:  # pragma: no cover - a config without mode is a peer
        mode = "peer"
    if mode in (None, "peer"):
        cfg.insert_json5("listen/endpoints", "[]")
    return cfg


def secure_config(cfg, keys_dir: PathLike, run_id: str, n_robots: int, role: str, robot: int | None = None,
                  listener: bool | None = None):
    """One call per process: ``role`` in :data:`ROLES`; ``listener`` defaults to ``role`` in
    :data:`LISTENER_ROLES`.  The keys directory must hold the robots' keys (``swarm keys``);
    the service secret is made there when missing (by the first listener)."""
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r} (known: {', '.join(ROLES)})")
    listener = role in LISTENER_ROLES if listener is None else bool(listener)
    if listener:
        return apply_listener(cfg, keys_dir, run_id, n_robots, role)
    return apply_connector(cfg, keys_dir, role, robot)


def connector_config(settings, keys_dir: PathLike, role: str, robot: int | None = None):
    """A :class:`zenoh.Config` for a process that joins a secure run from outside the nodes
    (the launcher's progress watcher, ``swarm faults``, ``swarm telemetry``): ``settings`` (a
    :class:`swarm.transport.TransportSettings`) built, gossip off, ``role``'s credential
    (:func:`apply_connector`: in peer mode no listener)."""
    from .transport import build_config

    cfg = build_config(settings)
    cfg.insert_json5("scouting/gossip/enabled", "false")
    return apply_connector(cfg, keys_dir, role, robot)


def outside_connector(settings, keys_dir: PathLike | None, role: str, missing_keys: str):
    """:func:`connector_config` for a CLI tool joining a ``--secure`` run as ``role``, with the
    user's mistakes as one-line :class:`swarm.errors.UsageError` messages: no key directory
    (``missing_keys`` says how to give one), client mode, or no readable credential."""
    from .keystore import KeyStoreError

    if keys_dir is None:
        raise UsageError(missing_keys)
    if settings.mode == "client":
        raise UsageError("--secure works in peer mode only")
    try:
        return connector_config(settings, keys_dir, role)
    except (KeyStoreError, OSError, ValueError) as exc:
        raise UsageError(f"--secure: no {role} credential: {exc}") from None
