"""The processes of the distributed runtime (see ``docs/distributed.md``).

- :mod:`swarm.nodes.sim_node`   - ``swarm sim``: the world and the clock (the zenoh hub);
- :mod:`swarm.nodes.radio_node` - ``swarm radio``: the radio medium (:class:`sim.radio.RadioModel`);
- :mod:`swarm.nodes.agent_node` - ``swarm agent --id K``: one robot's mind and controller.

Each node splits into a pure core (deterministic, no I/O: ``SimWorld``, ``RadioCore``,
``AgentCore``) and an asyncio shell that moves bytes over zenoh, so the cores are tested and
replayed without processes.  Every node writes its results under ``RUN_DIR/nodes/``.
"""
