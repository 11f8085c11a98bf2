"""Reading pickled user files without running their code.

A pickle can name any importable callable (``os.system``, ``builtins.eval``) and have it called while it loads,
so every pickle or ``.pth`` the package reads on a user's behalf goes through an allow-list of plain types:

- :func:`load_pickle` (pair-list ``.pkl`` files): builtins containers and scalars, and NumPy arrays, dtypes and
  scalars (the globals NumPy 1.x and 2.x pickles reference, under both ``numpy.core`` and ``numpy._core``).
- :func:`load_torch_array` (3DMatch ``.pth`` clouds): ``torch.load(weights_only=True)`` plus exactly the NumPy
  globals a ``torch.save``'d NumPy array needs (``_reconstruct``, ``ndarray``, ``dtype``).

A file that names anything else is refused with a one-line :class:`~hybridpoint.errors.FileFormatError`
naming the file and the refused global; nothing it names is imported or called.
"""

from __future__ import annotations

import _compat_pickle
import codecs
import os
import pickle
import re
from collections import OrderedDict
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable

from ..errors import FileFormatError

__all__ = ["load_pickle", "load_torch_array", "allowed_pickle_globals"]

_NUMPY_MODULES = ("numpy.core", "numpy._core")  # NumPy 1.x pickles name numpy.core, 2.x numpy._core
_NUMPY_SCALAR_TYPES = ("bool_", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64",
                       "float16", "float32", "float64", "longdouble", "complex64", "complex128", "clongdouble",
                       "str_", "bytes_", "datetime64", "timedelta64")


def _latin1_encode(text: str, encoding: str = "utf-8") -> bytes:
    """``_codecs.encode`` as protocol-2 pickles use it for bytes (``encode(text, 'latin1')``), and nothing else."""
    if codecs.lookup(encoding).name not in ("latin-1", "iso8859-1", "utf-8"):
        raise pickle.UnpicklingError(f"refused codec '{encoding}' for _codecs.encode")
    return codecs.encode(text, encoding)


@lru_cache(maxsize=1)
def allowed_pickle_globals() -> dict[str, Any]:
    """``"module.name"`` → object for every global :func:`load_pickle` admits."""
    import numpy as np

    try:
        from numpy._core import multiarray, numeric
    except ImportError:  # NumPy 1.x
        from numpy.core import multiarray, numeric  # type: ignore[no-redef]
    allowed: dict[str, Any] = {f"builtins.{t.__name__}": t
                               for t in (set, frozenset, complex, bytearray)}
    allowed["_codecs.encode"] = _latin1_encode
    allowed["collections.OrderedDict"] = OrderedDict
    allowed.update({"numpy.ndarray": np.ndarray, "numpy.dtype": np.dtype})
    for module in _NUMPY_MODULES:
        allowed[f"{module}.multiarray._reconstruct"] = multiarray._reconstruct
        allowed[f"{module}.multiarray.scalar"] = multiarray.scalar
        allowed[f"{module}.numeric._frombuffer"] = numeric._frombuffer
    for name in _NUMPY_SCALAR_TYPES:
        allowed[f"numpy.{name}"] = getattr(np, name)
    return allowed


class _RefusedGlobal(pickle.UnpicklingError):
    def __init__(self, name: str):
        super().__init__(name)
        self.name = name


class _RestrictedUnpickler(pickle.Unpickler):
    """Resolves only allow-listed globals; anything else is refused before it is imported."""

    def find_class(self, module: str, name: str) -> Any:
        # Python 2 names (protocol < 3 pickles), as pickle's own find_class maps them; no allowed name is remapped.
        if (module, name) in _compat_pickle.NAME_MAPPING:
            module, name = _compat_pickle.NAME_MAPPING[(module, name)]
        module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        found = allowed_pickle_globals().get(f"{module}.{name}")
        if found is None:
            raise _RefusedGlobal(f"{module}.{name}")
        return found


_PICKLE_TYPES = "plain containers, numbers, strings and NumPy arrays"
_PTH_TYPES = "tensors, numeric NumPy arrays and plain containers"


def _refused(path: Path, name: str, admitted: str = _PICKLE_TYPES) -> FileFormatError:
    return FileFormatError(f"{path}: refused to unpickle: it references '{name}', which is not an allowed type "
                           f"(only {admitted} are read, so a file cannot run code)")


def _oneline(exc: BaseException) -> str:
    text = " ".join(str(exc).split())[:200]
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def load_pickle(path: str | os.PathLike[str], what: str = "pickle") -> Any:
    """Unpickle a user's file, admitting only builtins containers/scalars and NumPy arrays, dtypes and scalars.

    Raises:
        FileFormatError: the file is missing, unreadable, corrupt, or references a global outside the allow-list
            (one line naming the file and, for a refusal, the global).
    """
    path = Path(os.fspath(path))
    try:
        with open(path, "rb") as f:
            return _RestrictedUnpickler(f).load()
    except _RefusedGlobal as exc:
        raise _refused(path, exc.name) from None
    except Exception as exc:  # truncated / not a pickle / OSError: anything from EOFError to IsADirectoryError
        raise FileFormatError(f"{path}: not a readable {what} ({_oneline(exc)})") from None


def _torch_numpy_globals() -> list[tuple[Callable[..., Any], str]]:
    """The NumPy globals of a ``torch.save``'d NumPy array (the 3DMatch fragments: float64), under both module
    names. torch also checks the class of each dtype it builds (``numpy.dtypes.Float64DType``): the numeric ones
    are admitted, so float32 or integer clouds load too."""
    import numpy as np

    allowed = allowed_pickle_globals()
    names = ["numpy.ndarray", "numpy.dtype"] + [f"{m}.multiarray._reconstruct" for m in _NUMPY_MODULES]
    dtype_classes = [type(np.dtype(t)) for t in _NUMPY_SCALAR_TYPES[:12]]  # bool_ to float64
    return [(allowed[name], name) for name in names] + [(c, f"numpy.dtypes.{c.__name__}") for c in dtype_classes]


# torch's wordings of a refusal: "Unsupported global: GLOBAL x.y", "unsupported GLOBAL x.y whose module x is
# blocked", "Can only build Tensor, ... but got <class 'x.y'>".
_UNSUPPORTED_GLOBAL = re.compile(r"(?:GLOBAL |but got <class ')([\w.]+)")


def load_torch_array(path: str | os.PathLike[str]) -> Any:
    """``torch.load`` of a user's ``.pth`` with ``weights_only=True`` and only the NumPy array globals allowed:
    tensors, NumPy arrays and plain containers of them load; anything else is refused with one line.

    Returns:
        whatever the file holds (typically an (N, 3) float64 NumPy array, a tensor, or a dict of them).
    """
    import torch

    path = Path(os.fspath(path))
    try:
        with torch.serialization.safe_globals(_torch_numpy_globals()):
            return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        match = _UNSUPPORTED_GLOBAL.search(str(exc))
        if match:
            raise _refused(path, match.group(1), _PTH_TYPES) from None
        raise FileFormatError(f"{path}: not a readable .pth file ({_oneline(exc)})") from None
    except Exception as exc:  # truncated zip, not a torch file, OSError ...
        raise FileFormatError(f"{path}: not a readable .pth file ({_oneline(exc)})") from None
