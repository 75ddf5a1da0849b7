"""The ``iabc`` command line: the parser and its dispatch (:mod:`.parser`) and one handler module
per job (:mod:`.calibrate`, :mod:`.compensate`, :mod:`.demo`, :mod:`.quality`, :mod:`.plan`,
:mod:`.simulate`)."""

from .parser import build_parser, main

__all__ = ["main", "build_parser"]
