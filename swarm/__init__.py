"""Distributed runtime and command line: Zenoh transport, MAVLink codec, wire schemas,
sim / radio / agent nodes, launcher, fault injection, telemetry."""
