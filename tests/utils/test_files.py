"""atomic_write: all or nothing, one-line errors, sane permissions."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import pytest

from hybridpoint.data import io
from hybridpoint.errors import FileFormatError
from hybridpoint.utils.files import atomic_write


def _leftovers(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir() if p.name.endswith(".tmp"))


def test_atomic_write_failure_keeps_old_file(tmp_path):
    path = tmp_path / "keep.bin"
    path.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with atomic_write(path) as f:
            f.write(b"partial new content")
            raise RuntimeError("boom")
    assert path.read_bytes() == b"old" and _leftovers(tmp_path) == []
    # an OSError while writing (disk full) becomes a one-line FileFormatError naming the file
    def disk_full():
        with atomic_write(path) as f:
            f.write(b"x")
            raise OSError(errno.ENOSPC, "No space left on device")
    with pytest.raises(FileFormatError) as err:
        disk_full()
    assert str(path) in str(err.value) and "No space left" in str(err.value) and "\n" not in str(err.value)
    assert path.read_bytes() == b"old" and _leftovers(tmp_path) == []


def test_atomic_write_success_and_mode(tmp_path):
    path = tmp_path / "new.txt"
    with atomic_write(path, "w") as f:
        f.write("héllo\n")
    assert path.read_text(encoding="utf-8") == "héllo\n" and _leftovers(tmp_path) == []
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's 0600
    os.chmod(path, 0o640)
    with atomic_write(path, "w") as f:
        f.write("again")
    assert path.stat().st_mode & 0o777 == 0o640  # an existing file keeps its permissions
    with pytest.raises(ValueError):
        with atomic_write(path, "a"):
            pass


def test_still_importable_from_data_io():
    assert io.atomic_write is atomic_write
