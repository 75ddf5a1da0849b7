"""The ``iabc`` command line: argument parsing (:mod:`.main`) and the subcommands (:mod:`.commands`)."""

from .main import build_parser, main

__all__ = ["main", "build_parser"]
