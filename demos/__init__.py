"""Demonstrations: scripted experts, recording, Minari datasets. Importing this registers `testbed demos`."""

from demos.cli import app
from testbed.registry import SUBCOMMANDS

SUBCOMMANDS["demos"] = app
