"""msgpack messages of the distributed runtime: schemas, validating codecs, the reject counter.

Every message is one msgpack map ``{"v": SCHEMA_VERSION, "t": <type>, ...}``; one module per
message family, each with its schema in its docstring:

- :mod:`swarm.wire.sensor`  ``t = "sensor"``: one robot's true state and sensor window (sim -> agent);
- :mod:`swarm.wire.share`   ``t = "share"`` (agent -> radio) and ``t = "rx"``, the radio's delivery bundles;
- :mod:`swarm.wire.control` ``t = "faults"`` / ``t = "run"``: fault injection and run control;
- :mod:`swarm.wire.runtime` ``t = "world"`` / ``"ready"`` / ``"progress"``: the nodes' own
  world state, readiness handshake and progress reports;
- :mod:`swarm.wire.fields`  the envelope, size limits and field validators the codecs share;
- :mod:`swarm.wire.rejects` :class:`~swarm.wire.rejects.WireError` and the per-node reject counter.

Arrays always travel as raw little-endian bytes, never as lists of numbers.  The decoders check
everything before use: total size (before unpacking), msgpack well-formedness, schema version,
type tag, required fields and their types, integer ranges, dtypes, shapes (lengths are checked
against limits before anything is allocated), finite floats, and the id in the message against
the id in the key (``expect_id``).  Any problem raises one ``WireError`` with a ``kind`` from
``REJECT_KINDS``; nodes catch it and count it with a ``RejectCounter``.
"""
