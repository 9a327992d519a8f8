"""Reading model pickles as data, without running the code a pickle can name.

A pickle is a program: each global it names is imported and called while it
loads, so a crafted file can run anything. Model files (FLAME's
generic_model.pkl, DECA's landmark_embedding.npy) need only a handful of
globals to rebuild numpy arrays, sparse matrices and chumpy arrays. This
reader admits exactly those and refuses every other global before it is
imported.

chumpy (long unmaintained, needs old numpy) and scipy.sparse are never
imported: their objects load as `Captured` stand-ins that keep the pickled
state, and `plain_array` turns a stand-in into a numpy array.
"""

from __future__ import annotations

import collections
import copyreg
import functools
import os
import pickle
from typing import Any, BinaryIO

import numpy as np
from numpy._core.multiarray import _reconstruct, scalar
from numpy._core.numeric import _frombuffer

_CHUMPY_MODULES = ("chumpy.ch", "chumpy.reordering", "chumpy.ch_ops")
# FLAME's largest matrix is 5023 x 5023 at most (its J_regressor is 5 x 5023); far above, a file is damaged.
MAX_SIDE = 1_000_000
MAX_DENSE_ELEMENTS = 64 * 2**20
# scipy moved its sparse classes into private modules; pickles name either.
_SPARSE_CLASSES = {
    ("scipy.sparse.csc", "csc_matrix"): "csc",
    ("scipy.sparse._csc", "csc_matrix"): "csc",
    ("scipy.sparse.csr", "csr_matrix"): "csr",
    ("scipy.sparse._csr", "csr_matrix"): "csr",
}


class UnsafePickleError(pickle.UnpicklingError):
    """A pickle names a global outside the admitted data types; nothing of it was run."""

    def __init__(self, path: str | os.PathLike[str], global_name: str) -> None:
        self.path = os.fspath(path)
        self.global_name = global_name
        super().__init__(
            f"{self.path}: refused to load {global_name}: a model file may only contain numpy, "
            f"scipy.sparse and chumpy arrays, so this file is damaged, not a model file, or malicious"
        )


class Captured:
    """Stand-in for an object of a class that is not imported (chumpy, scipy.sparse).

    Loading calls __setstate__ with the object's pickled attributes, which
    this keeps in `state`. `source` names the class the pickle asked for.
    """

    source = ""

    def __setstate__(self, state: Any) -> None:
        self.state = state


class _Inert(Captured):
    """Stand-in for a value the caller has declared it will not read (e.g. a torch tensor).

    Whatever the pickle calls it with is dropped: nothing of the real class runs.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.state = None


@functools.cache
def _stand_in(base: type[Captured], module: str, name: str) -> type[Captured]:
    return type(name, (base,), {"source": f"{module}.{name}"})


def _latin1_bytes(text: str, encoding: str) -> bytes:
    """Python 3 writes bytes into protocol-2 pickles as _codecs.encode(text, 'latin1')."""
    if encoding not in ("latin1", "latin-1"):
        raise pickle.UnpicklingError(f"unexpected encoding {encoding!r} for pickled bytes")
    return text.encode("latin1")


def _admitted_globals() -> dict[tuple[str, str], Any]:
    admitted: dict[tuple[str, str], Any] = {("numpy", "ndarray"): np.ndarray, ("numpy", "dtype"): np.dtype}
    for core in ("numpy.core", "numpy._core"):  # numpy 1 and numpy 2 names
        admitted[(f"{core}.multiarray", "_reconstruct")] = _reconstruct
        admitted[(f"{core}.multiarray", "scalar")] = scalar
        admitted[(f"{core}.numeric", "_frombuffer")] = _frombuffer  # arrays under protocol 5
    # Python 2 pickles say __builtin__ and copy_reg. chumpy's state holds sets;
    # protocols 0 and 1 rebuild plain objects through copyreg._reconstructor,
    # which can only instantiate classes that are themselves admitted here.
    for builtins_name in ("builtins", "__builtin__"):
        for kind in (set, frozenset, slice, object):
            admitted[(builtins_name, kind.__name__)] = kind
    for copyreg_name in ("copyreg", "copy_reg"):
        admitted[(copyreg_name, "_reconstructor")] = copyreg._reconstructor
    admitted[("_codecs", "encode")] = _latin1_bytes
    admitted[("collections", "OrderedDict")] = collections.OrderedDict
    return admitted


_ADMITTED = _admitted_globals()


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file: BinaryIO, path: str | os.PathLike[str], inert_modules: tuple[str, ...]) -> None:
        super().__init__(file, encoding="latin1")  # FLAME pickles are Python 2 pickles
        self._path = path
        self._inert_modules = inert_modules

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _ADMITTED:
            return _ADMITTED[(module, name)]
        if module in _CHUMPY_MODULES or (module, name) in _SPARSE_CLASSES:
            return _stand_in(Captured, module, name)
        if any(module == inert or module.startswith(inert + ".") for inert in self._inert_modules):
            return _stand_in(_Inert, module, name)
        raise UnsafePickleError(self._path, f"{module}.{name}")


def load(file: BinaryIO, path: str | os.PathLike[str], inert_modules: tuple[str, ...] = ()) -> Any:
    """Unpickle from `file` (read from `path`, named in errors), admitting only data types.

    Globals from `inert_modules` load as inert stand-ins instead of being refused:
    for files that hold values the caller never reads.
    """
    return _RestrictedUnpickler(file, path, inert_modules).load()


def plain_array(value: Any) -> np.ndarray:
    """A loaded value as a numpy array.

    Arrays stay as they are, chumpy arrays give their stored value, sparse matrices become dense.

    Raises TypeError naming what the value is when it is none of those
    (e.g. a chumpy expression, whose value only chumpy could compute).
    """
    if isinstance(value, np.ndarray):
        return value
    if isinstance(value, Captured):
        source = type(value).source
        state = getattr(value, "state", None)
        if source == "chumpy.ch.Ch" and isinstance(state, dict) and "x" in state:
            return plain_array(state["x"])
        module_and_name = tuple(source.rsplit(".", 1))
        if module_and_name in _SPARSE_CLASSES and isinstance(state, dict):
            return _dense(state, _SPARSE_CLASSES[module_and_name])  # type: ignore[index]
        raise TypeError(f"a {source} object, which cannot be read as an array without its library")
    raise TypeError(f"a {type(value).__name__}, not an array")


def _dense(state: dict[str, Any], compressed: str) -> np.ndarray:
    """Rebuild a CSC or CSR matrix from its pickled attributes, as a dense array."""
    if not {"_shape", "data", "indices", "indptr"} <= state.keys():
        raise TypeError(f"a sparse matrix without the expected attributes (found {sorted(state)})")
    data, indices, indptr = (np.asarray(state[key]) for key in ("data", "indices", "indptr"))
    shape = state["_shape"]
    # Checked before anything is allocated: a damaged or hostile file must not ask for terabytes.
    if (not isinstance(shape, (tuple, list)) or len(shape) != 2
            or not all(isinstance(n, (int, np.integer)) and 0 <= n <= MAX_SIDE for n in shape)
            or shape[0] * shape[1] > MAX_DENSE_ELEMENTS):
        raise TypeError(f"a sparse matrix of shape {shape!r}, expected two sides of at most {MAX_SIDE} "
                        f"and {MAX_DENSE_ELEMENTS} elements in all")
    major_side = shape[1] if compressed == "csc" else shape[0]
    minor_side = shape[0] if compressed == "csc" else shape[1]
    if (data.ndim != 1 or indices.shape != data.shape or indptr.shape != (major_side + 1,)
            or not np.issubdtype(indices.dtype, np.integer) or not np.issubdtype(indptr.dtype, np.integer)
            or (len(indptr) and (indptr[0] != 0 or indptr[-1] != len(data) or np.any(np.diff(indptr) < 0)))
            or (len(indices) and (indices.min() < 0 or indices.max() >= minor_side))):
        raise TypeError(f"a sparse matrix of shape {tuple(shape)} whose data, indices and indptr do not fit it")
    dense = np.zeros(tuple(int(n) for n in shape), dtype=data.dtype)
    major = np.repeat(np.arange(len(indptr) - 1), np.diff(indptr))
    rows, cols = (indices, major) if compressed == "csc" else (major, indices)
    np.add.at(dense, (rows, cols), data)  # add, as scipy does for repeated entries
    return dense
