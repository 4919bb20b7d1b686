"""Zenoh transport: the only package that imports zenoh (arrives with the runtime)."""
