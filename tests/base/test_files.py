"""forcewatch.base.files: a file appears whole or not at all; one naming scheme for staging."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from forcewatch.base.files import (
    AtomicFile,
    atomic_write_json,
    replace_dir,
    resumable_staging_dir,
    staging_dir,
)


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if ".tmp-" in p.name)


def test_a_clean_exit_renames_the_written_file_into_place_with_the_umask_mode(
    tmp_path: Path,
) -> None:
    target = tmp_path / "sub" / "a.bin"
    with AtomicFile(target) as tmp:
        assert tmp.parent == target.parent and tmp.name.startswith(".a.bin.tmp-")
        tmp.write_bytes(b"payload")
        assert not target.exists()  # nothing visible before the commit
    assert target.read_bytes() == b"payload"
    mask = os.umask(0)
    os.umask(mask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~mask  # not mkstemp's 0600
    assert _leftovers(target.parent) == []


def test_an_exception_leaves_the_old_file_and_no_temporary(tmp_path: Path) -> None:
    target = tmp_path / "a.json"
    atomic_write_json(target, {"v": 1})
    with pytest.raises(RuntimeError, match="half-way"), AtomicFile(target) as tmp:
        tmp.write_text('{"v": 2, "trunc')
        raise RuntimeError("half-way")
    assert target.read_text() == '{\n  "v": 1\n}\n'
    assert _leftovers(tmp_path) == []


def test_a_streaming_writer_commits_or_aborts_itself(tmp_path: Path) -> None:
    kept, dropped = AtomicFile(tmp_path / "kept.png", suffix=".png"), AtomicFile(tmp_path / "x")
    assert kept.tmp.suffix == ".png"  # libraries that pick the format by extension
    kept.tmp.write_bytes(b"png")
    dropped.tmp.write_bytes(b"x")
    assert kept.commit() == tmp_path / "kept.png"
    dropped.abort()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kept.png"]


def test_staging_folders_share_one_scheme_and_stale_ones_go(tmp_path: Path) -> None:
    out = tmp_path / "episodes"
    (tmp_path / ".episodes.tmp-killed").mkdir()  # what a killed run leaves behind
    staging = staging_dir(out)
    assert staging.name.startswith(".episodes.tmp-") and staging.is_dir()
    assert not (tmp_path / ".episodes.tmp-killed").exists()
    (staging / "a").write_text("new")
    out.mkdir()
    (out / "a").write_text("old")
    replace_dir(staging, out)
    assert (out / "a").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["episodes"]
    assert resumable_staging_dir(out) == tmp_path / ".episodes.partial"
    assert not (tmp_path / ".episodes.partial").exists()  # named, not made
