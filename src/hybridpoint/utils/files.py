"""Writing files safely: :func:`atomic_write` (checkpoints, logs, pictures, HTML, tables all go through it)."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any, Union

from ..errors import FileFormatError

PathLike = Union[str, "os.PathLike[str]"]

_UMASK = os.umask(0)  # the umask can only be read by setting it: once, at import
os.umask(_UMASK)


def _oneline(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text[:240]}" if text else type(exc).__name__


def _fail(path: Path, problem: str) -> FileFormatError:
    return FileFormatError(f"{path}: {problem}")


@contextmanager
def atomic_write(path: PathLike, mode: str = "wb") -> Iterator[IO[Any]]:
    """Yield a file that replaces ``path`` only once the block finishes without error.

    The data goes to a temporary file in the same directory, is fsync'ed, then ``os.replace``'d over
    ``path``; on any error the temporary file is removed and an existing ``path`` is left untouched.
    ``mode`` is ``"wb"`` or ``"w"`` (UTF-8 text, ``\n`` line ends). OS errors become :class:`FileFormatError`
    naming ``path``.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_write mode must be 'wb' or 'w', got {mode!r}")
    path = Path(os.fspath(path))
    if path.is_dir():
        raise _fail(path, "is a directory, cannot write a file there")
    if not path.parent.is_dir():
        raise _fail(path, f"cannot write: directory {path.parent} does not exist")
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as exc:
        raise _fail(path, f"cannot write ({_oneline(exc)})") from None
    try:
        with os.fdopen(fd, mode, **({"encoding": "utf-8", "newline": "\n"} if mode == "w" else {})) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, path.stat().st_mode & 0o7777 if path.exists() else 0o666 & ~_UMASK)
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(exc, OSError):
            raise _fail(path, f"cannot write ({_oneline(exc)})") from None
        raise
