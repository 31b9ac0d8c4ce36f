"""Telemetry bridge: watches one run over Zenoh and publishes it to MQTT (and to a ground station).

``swarm telemetry --mqtt HOST:PORT --run-id ID [--connect ENDPOINT ...] [--mavlink-udp HOST:PORT]``

What it reads (all under ``swarm/<run_id>/``, see :mod:`swarm.keys`)
    ``robot/*/mavlink/down``   the sim's HEARTBEAT + LOCAL_POSITION_NED per robot (validated
                               with :class:`~swarm.mavlink.MavlinkParser`; bad bytes are
                               dropped and counted per kind, never crash the bridge)
    ``alive/*``                liveliness tokens: which robots and services are up
    ``ctl/**``                 ``ctl/progress`` (the sim's tick, coverage, live / lost robots,
                               failsafes, done), fault commands, run start/stop, and any other
                               status map a node publishes there (msgpack or JSON; its
                               ``coverage`` and ``tick`` are picked up); ``ctl/world`` and
                               ``ctl/ready`` are the nodes' own business and are skipped
    ``radio/tx/*``, ``radio/rx/*``  share messages sent / delivered per robot (counts and
                               bytes only; ``--no-radio-stats`` turns this off)

What it publishes (MQTT topics under ``<prefix>/<run_id>/``, prefix ``swarm`` by default; JSON)
    ``robot/<id>/pose``        ``{tick, x, y, vx, vy}`` (px, px/s; latest per ``--period``)
    ``robot/<id>/link``        downlink and radio statistics of the robot (retained, per
                               ``--stats-period``): frames, rejects, missed ticks, heartbeats,
                               share messages sent / delivered, liveliness
    ``coverage``               ``{tick, coverage}`` whenever a status message carries one (retained)
    ``status/<name>``          each ``ctl/<name>`` status map mirrored as JSON (retained)
    ``faults``                 the last fault command seen on ``ctl/faults`` (retained)
    ``summary``                the swarm summary (retained): live robots, tick, coverage,
                               services, totals, rejects
    ``telemetry``              ``{"state": "online" | "stopped" | "offline"}`` (retained; the
                               broker publishes ``offline`` as the will if the bridge dies)

The bridge keeps only the latest state (no unbounded queue): when the broker is away it
reconnects with back-off and then republishes everything current.  SIGINT / SIGTERM end it
cleanly: a last flush, a final summary and ``telemetry: stopped``.

The package splits the bridge by concern:

- :mod:`swarm.telemetry.topics`  MQTT topic names and the JSON form of what is published;
- :mod:`swarm.telemetry.state`   :class:`~swarm.telemetry.state.TelemetryState`, the bridge's
  state machine, free of I/O (zenoh samples in, MQTT messages out);
- :mod:`swarm.telemetry.bridge`  the process: zenoh subscriptions, the MQTT client with its
  reconnects, the ground-station forwarder (:func:`~swarm.telemetry.bridge.run_telemetry`);
- :mod:`swarm.telemetry.launch`  how ``swarm run`` and compose start one: ``--mqtt`` /
  ``--mavlink-udp`` and the process's command line, built the way
  :func:`swarm.launcher.node_commands` builds the nodes'.
"""
