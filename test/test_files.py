"""lhdyn_ros.files: atomic writes, the directory swap, stale-temp cleanup, pid liveness, digests."""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import pytest

from lhdyn_ros import files


def _dead_pid() -> int:
    """A pid no process has: above the kernel's largest (``os.kill`` answers ESRCH)."""
    return int(Path("/proc/sys/kernel/pid_max").read_text()) + 1


def test_a_failing_writer_leaves_the_old_file_and_no_temporary_file(tmp_path):
    path = files.write_text(tmp_path / "a.json", "old\n")

    def torn(tmp):
        tmp.write_text("half")
        raise RuntimeError("killed mid-write")

    with pytest.raises(RuntimeError):
        files.write_atomic(path, torn)
    assert path.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]


def test_write_json_bytes_and_text_replace_the_whole_file_and_create_the_parent(tmp_path):
    path = files.write_json(tmp_path / "sub" / "r.json", {"x": [1, 2]})
    assert json.loads(path.read_text()) == {"x": [1, 2]} and path.read_text().endswith("}\n")
    files.write_bytes(path, b"\x00\x01")
    assert path.read_bytes() == b"\x00\x01"
    files.write_text(path, "é")
    assert path.read_text(encoding="utf-8") == "é"
    assert sorted(p.name for p in path.parent.iterdir()) == ["r.json"]


def test_replace_dir_swaps_a_built_directory_into_place_and_removes_the_old_one(tmp_path):
    out = tmp_path / "ds"
    for content in ("first", "second"):
        tmp = files.temp_dir(out)
        assert tmp.parent == tmp_path and tmp.name.startswith(".ds.tmp-") and not any(tmp.iterdir())
        (tmp / "data.txt").write_text(content)
        files.replace_dir(tmp, out)
        assert (out / "data.txt").read_text() == content
        assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_clean_stale_removes_only_what_dead_writers_left(tmp_path):
    dead, live = _dead_pid(), os.getppid()
    gone = [tmp_path / f".model.pt.tmp-{dead}", tmp_path / f".ds.old-{dead}"]
    kept = [tmp_path / f".model.pt.tmp-{live}", tmp_path / f".model.pt.tmp-{os.getpid()}",
            tmp_path / "model.pt", tmp_path / f"model.pt.tmp-{dead}"]  # not hidden: not ours
    gone[0].write_bytes(b"torn")
    gone[1].mkdir()
    (gone[1] / "f").write_text("x")
    for p in kept:
        p.write_bytes(b"x")
    other = tmp_path / f".other.tmp-{dead}"
    other.write_bytes(b"x")
    assert files.clean_stale(tmp_path, "ds") == 1 and not gone[1].exists() and other.exists()
    assert files.clean_stale(tmp_path) == 2
    assert not gone[0].exists() and not other.exists() and all(p.exists() for p in kept)


def test_pid_alive_and_file_sha256(tmp_path):
    assert files.pid_alive(os.getpid()) and not files.pid_alive(_dead_pid())
    path = files.write_bytes(tmp_path / "b", b"abc" * 1000)
    assert files.file_sha256(path) == hashlib.sha256(b"abc" * 1000).hexdigest()
