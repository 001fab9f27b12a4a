"""Loading untrusted pickles without running their code.

Dataset pickles (mmdetection3d info files, NAVSIM/OpenScene logs) are downloaded from the
internet and shared between labs; :func:`pickle.load` on them would import and call whatever
global a file names. :func:`load_pickle` resolves only the globals those formats need to
rebuild their data: builtin containers, ``collections`` mappings and NumPy arrays, dtypes
and scalars. Anything else is refused with an :class:`~cmmi_bench.core.errors.InputError` that
names the file and the global, before any of it is imported.

Examples
--------
>>> import pickle, tempfile, numpy as np, os
>>> path = os.path.join(tempfile.mkdtemp(), "infos.pkl")
>>> with open(path, "wb") as f:
...     pickle.dump({"infos": [{"token": "t0", "gt_boxes": np.zeros((2, 7))}]}, f)
>>> load_pickle(path)["infos"][0]["gt_boxes"].shape
(2, 7)
"""

from __future__ import annotations

import pickle
from os import PathLike
from pathlib import Path
from typing import Any

from cmmi_bench.core.errors import InputError

#: (module, name) pairs a dataset pickle may reference. NumPy appears under both its 1.x
#: (``numpy.core``) and 2.x (``numpy._core``) module paths, since files written by either are
#: in circulation.
ALLOWED_GLOBALS: frozenset[tuple[str, str]] = frozenset(
    {
        # protocol-2 pickles spell bytes (e.g. array buffers) as _codecs.encode(text, "latin1")
        ("_codecs", "encode"),
        ("builtins", "set"),
        ("builtins", "frozenset"),
        ("builtins", "complex"),
        ("builtins", "slice"),
        ("builtins", "range"),
        ("collections", "OrderedDict"),
        ("collections", "defaultdict"),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "scalar"),
        ("numpy.core.numeric", "_frombuffer"),
        ("numpy._core.numeric", "_frombuffer"),
    }
)


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file: Any, path: str) -> None:
        super().__init__(file)
        self._path = path

    def find_class(self, module: str, name: str) -> Any:
        if module == "__builtin__":  # protocol < 3 files spell builtins the Python 2 way
            module = "builtins"
        # numpy.dtypes.Float64DType and friends: dtype classes that NumPy 2 pickles by name.
        if (module, name) in ALLOWED_GLOBALS or (module == "numpy.dtypes" and name.endswith("DType")):
            return super().find_class(module, name)
        raise InputError(
            self._path,
            None,
            "a pickle of plain containers and NumPy arrays (no other Python objects)",
            got=f"a reference to the global {module}.{name}, refused without importing it",
        )


def load_pickle(path: str | PathLike[str]) -> Any:
    """Unpickle ``path``, resolving only the globals in :data:`ALLOWED_GLOBALS`.

    Raises
    ------
    InputError
        When the file is missing, truncated or not a pickle, or names any other global.
    """
    file = Path(path)
    try:
        with file.open("rb") as handle:
            return _RestrictedUnpickler(handle, str(file)).load()
    except InputError:
        raise
    except FileNotFoundError:
        raise InputError(file, None, "an existing pickle file", got="no such file") from None
    except (
        pickle.UnpicklingError,
        EOFError,
        ValueError,
        TypeError,
        IndexError,
        AttributeError,
        ImportError,
        KeyError,
        MemoryError,
    ) as exc:
        # MemoryError: a corrupted length field asks for an absurd allocation
        raise InputError(file, None, "a complete, valid pickle", got=f"{type(exc).__name__}: {exc}"[:200]) from None
