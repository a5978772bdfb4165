"""Distributed-fleet tests: real processes and a real Zenoh router on loopback."""
