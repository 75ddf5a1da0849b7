"""Fixtures of the node tests (test_nodes_support.py holds them with the helpers)."""
from test_nodes_support import procs  # noqa: F401 - the fixture, for every test here
