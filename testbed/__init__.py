"""The shared kernel of the manipulation testbed."""

__version__ = "0.1.0"
