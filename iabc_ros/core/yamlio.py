"""YAML reading with libyaml's parser when PyYAML has it (4-5× faster than the pure-Python
one: ~15 ms of CPU less per calibration.yaml, read at every start-up). The same documents:
only the scanner and parser are C, the constructors and resolvers are ``SafeLoader``'s."""

from __future__ import annotations

from typing import Any

import yaml

__all__ = ["safe_load", "YAMLError"]

YAMLError = yaml.YAMLError
_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def safe_load(stream: Any) -> Any:
    """``yaml.safe_load(stream)`` (a str, bytes or a file), through libyaml when present."""
    return yaml.load(stream, Loader=_LOADER)
