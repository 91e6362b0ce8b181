"""In-place BLAS kernels on sub-blocks of a larger buffer (scipy's own BLAS, via ctypes).

``scipy.linalg.blas.dsyrk`` works in place only on a whole contiguous matrix; the joint
covariance lives in the top-left corner of a buffer with spare capacity (so augmenting does not
move N² numbers), i.e. with a leading dimension larger than N. The Fortran entry point takes
that leading dimension, so this module calls the ``dsyrk`` that scipy exports for Cython
(``scipy.linalg.cython_blas``) through ctypes: one symmetric rank-k update of one triangle, in
place, no temporary. Where that entry point cannot be loaded, a numpy fallback does the same
arithmetic with one N×N temporary.
"""

from __future__ import annotations

import ctypes
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

_c_int_p = ctypes.POINTER(ctypes.c_int)
_c_double_p = ctypes.POINTER(ctypes.c_double)


def _load_dsyrk() -> Callable[..., None] | None:
    try:
        from scipy.linalg import cython_blas

        capsule = cython_blas.__pyx_capi__["dsyrk"]
        get_name = ctypes.pythonapi.PyCapsule_GetName
        get_name.restype, get_name.argtypes = ctypes.c_char_p, [ctypes.py_object]
        get_pointer = ctypes.pythonapi.PyCapsule_GetPointer
        get_pointer.restype = ctypes.c_void_p
        get_pointer.argtypes = [ctypes.py_object, ctypes.c_char_p]
        address = get_pointer(capsule, get_name(capsule))
    except (ImportError, KeyError, AttributeError, ValueError):
        return None
    prototype = ctypes.CFUNCTYPE(
        None,
        ctypes.c_char_p,  # uplo
        ctypes.c_char_p,  # trans
        _c_int_p,  # n
        _c_int_p,  # k
        _c_double_p,  # alpha
        ctypes.c_void_p,  # a
        _c_int_p,  # lda
        _c_double_p,  # beta
        ctypes.c_void_p,  # c
        _c_int_p,  # ldc
    )
    return prototype(address)


_DSYRK = _load_dsyrk()


def syrk_lower_inplace(buffer: FloatArray, n: int, a: FloatArray, alpha: float) -> None:
    """buffer[:n, :n] ← buffer[:n, :n] + alpha · a aᵀ on the lower triangle only (i ≥ j).

    ``buffer`` is a Fortran-ordered float64 square buffer (its leading dimension may exceed
    n); ``a`` is (n, k). The upper triangle of the block is left untouched. A C-ordered ``a``
    (each row's k entries contiguous) is passed as it is, as the transpose of a Fortran (k, n)
    matrix (dsyrk's trans = "T"): OpenBLAS runs that case about 15 % faster at n = 2,000 and
    gives the same bits as trans = "N" on the Fortran copy.
    """
    if not (buffer.flags.f_contiguous and buffer.dtype == np.float64):
        raise ValueError("buffer must be a Fortran-ordered float64 array")
    k = a.shape[1]
    if n == 0 or k == 0:
        return
    rows_contiguous = a.flags.c_contiguous and a.dtype == np.float64
    a_blas = a if rows_contiguous else np.asfortranarray(a, dtype=np.float64)
    if _DSYRK is None:
        block = buffer[:n, :n]
        lower = np.tril_indices(n)
        block[lower] += alpha * (a_blas @ a_blas.T)[lower]
        return
    _DSYRK(
        b"L",
        b"T" if rows_contiguous else b"N",
        ctypes.byref(ctypes.c_int(n)),
        ctypes.byref(ctypes.c_int(k)),
        ctypes.byref(ctypes.c_double(alpha)),
        a_blas.ctypes.data,
        ctypes.byref(ctypes.c_int(k if rows_contiguous else n)),
        ctypes.byref(ctypes.c_double(1.0)),
        buffer.ctypes.data,
        ctypes.byref(ctypes.c_int(buffer.shape[0])),
    )
