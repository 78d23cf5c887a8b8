"""The one error fabrication raises for input it cannot turn into a wire."""

from __future__ import annotations


class FabricationError(ValueError):
    """A tool image or result that no bendable wire can be made from; the message says why."""
