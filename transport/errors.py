"""The one exception root of the transport package."""

from __future__ import annotations


class TransportError(Exception):
    """A Zenoh session could not be opened, or a key or endpoint is malformed."""
