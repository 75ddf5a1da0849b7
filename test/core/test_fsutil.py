"""Atomic writes (iabc_ros.core.fsutil): the target is replaced whole or not at all."""

from __future__ import annotations

import hashlib

import pytest

from iabc_ros.core.fsutil import (atomic_path, atomic_write, atomic_write_json, atomic_write_text,
                                  sha256_file)


def test_writes_replace_the_target_and_leave_no_temporary(tmp_path):
    p = tmp_path / "sub" / "a.txt"
    atomic_write_text(p, "one\n")
    atomic_write_text(p, "two\n")
    assert p.read_text() == "two\n"
    atomic_write_json(tmp_path / "b.json", {"k": [1, 2]})
    assert (tmp_path / "b.json").read_text().startswith("{")
    with atomic_path(tmp_path / "c.png", suffix=".png") as tmp:
        tmp.write_bytes(b"png")
    assert (tmp_path / "c.png").read_bytes() == b"png"
    assert sorted(q.name for q in tmp_path.rglob("*")) == ["a.txt", "b.json", "c.png", "sub"]


def test_a_failed_write_keeps_the_old_content(tmp_path):
    p = tmp_path / "a.txt"
    atomic_write_text(p, "old")
    with pytest.raises(RuntimeError):
        with atomic_write(p) as f:
            f.write("half")
            raise RuntimeError("disk full")
    assert p.read_text() == "old"
    with pytest.raises(RuntimeError):
        with atomic_path(tmp_path / "b.bin") as tmp:
            tmp.write_bytes(b"x")
            raise RuntimeError("boom")
    assert sorted(q.name for q in tmp_path.iterdir()) == ["a.txt"]


def test_sha256_file(tmp_path):
    data = bytes(range(256)) * 5000
    (tmp_path / "d").write_bytes(data)
    assert sha256_file(tmp_path / "d") == hashlib.sha256(data).hexdigest()
