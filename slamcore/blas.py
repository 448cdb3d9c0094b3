"""In-place symmetric rank-k BLAS updates on a sub-block of a larger row-major buffer.

NumPy and scipy's f2py wrappers copy any array that is not contiguous, so they cannot update the
leading n x n block of a capacity-sized covariance buffer in place. scipy exports the raw BLAS
routines for Cython (``scipy.linalg.cython_blas``); this module calls ``dsyrk`` and ``dsyr2k``
through those function pointers with an explicit leading dimension. Only the lower triangle (in
row-major terms) of the target is read and written.

``__pyx_capi__`` is not a public SciPy API: if a SciPy release stops exporting it, the same
updates run in NumPy on the block view (still in place, slower; ``NATIVE`` tells which).
"""

import ctypes

import numpy as np
import scipy.linalg.cython_blas as _cython_blas
from threadpoolctl import threadpool_limits

_c_int_p = ctypes.POINTER(ctypes.c_int)
_c_double_p = ctypes.c_void_p  # arrays go in by address (a.ctypes.data): a cast costs more than the call
_c_char_p = ctypes.c_char_p

_PyCapsule_GetPointer = ctypes.pythonapi.PyCapsule_GetPointer
_PyCapsule_GetPointer.restype = ctypes.c_void_p
_PyCapsule_GetPointer.argtypes = [ctypes.py_object, ctypes.c_char_p]
_PyCapsule_GetName = ctypes.pythonapi.PyCapsule_GetName
_PyCapsule_GetName.restype = ctypes.c_char_p
_PyCapsule_GetName.argtypes = [ctypes.py_object]


def _function(name: str, *argtypes):
    """The BLAS routine ``name`` from SciPy's Cython exports, or None if they are not there."""
    try:
        capsule = _cython_blas.__pyx_capi__[name]
        address = _PyCapsule_GetPointer(capsule, _PyCapsule_GetName(capsule))
    except (AttributeError, KeyError, TypeError, ValueError):
        return None
    return ctypes.CFUNCTYPE(None, *argtypes)(address) if address else None


_dsyrk = _function(
    "dsyrk", _c_char_p, _c_char_p, _c_int_p, _c_int_p, _c_double_p, _c_double_p, _c_int_p,
    _c_double_p, _c_double_p, _c_int_p,
)
_dsyr2k = _function(
    "dsyr2k", _c_char_p, _c_char_p, _c_int_p, _c_int_p, _c_double_p, _c_double_p, _c_int_p,
    _c_double_p, _c_int_p, _c_double_p, _c_double_p, _c_int_p,
)
_ONE = ctypes.c_double(1.0)
NATIVE = _dsyrk is not None and _dsyr2k is not None  # False: the NumPy fallback is in use


def one_blas_thread():
    """One BLAS thread, as a context manager or (called once) for the whole process. OpenBLAS
    splits the larger products and factorisations (from about 120 rows) over its threads, and
    their last bits change with the count, so whatever runs the estimator's arithmetic (a node, a
    replay in-process, a test, the relocaliser's fixes) does it with one: the same bits everywhere
    (a 320-landmark run replayed in-process with two threads had differed from its log)."""
    return threadpool_limits(limits=1, user_api="blas")


def _ptr(a: np.ndarray) -> int:
    """The address of an array's data: through the buffer protocol where it is writable (1 us,
    where ``a.ctypes.data`` costs 3, which at scan sizes is much of the update's time)."""
    return ctypes.addressof(ctypes.c_double.from_buffer(a)) if a.flags.writeable else a.ctypes.data


def _check(buf: np.ndarray, n: int, *factors: np.ndarray) -> None:
    if buf.dtype != np.float64 or not buf.flags.c_contiguous or buf.ndim != 2 or not buf.flags.writeable:
        raise ValueError("buffer must be a writable C-contiguous float64 matrix")
    if n > min(buf.shape):
        raise ValueError("block larger than buffer")
    for f in factors:
        if f.dtype != np.float64 or not f.flags.c_contiguous or f.shape[0] != n:
            raise ValueError("factors must be C-contiguous float64 with n rows")


def syrk_lower(buf: np.ndarray, n: int, a: np.ndarray, alpha: float) -> None:
    """``buf[:n, :n] += alpha * a @ a.T`` on the row-major lower triangle, in place."""
    _check(buf, n, a)
    k = a.shape[1]
    if n == 0 or k == 0:
        return
    if _dsyrk is None:
        buf[:n, :n] += alpha * (a @ a.T)
        return
    # Row-major lower triangle == column-major upper triangle; a (n x k, row-major) is the
    # column-major k x n matrix A with a @ a.T = A^T A, i.e. trans = 'T'.
    ld = ctypes.c_int(buf.shape[1])
    _dsyrk(b"U", b"T", ctypes.byref(ctypes.c_int(n)), ctypes.byref(ctypes.c_int(k)),
           ctypes.byref(ctypes.c_double(alpha)), _ptr(a), ctypes.byref(ctypes.c_int(k)),
           ctypes.byref(_ONE), _ptr(buf), ctypes.byref(ld))


def syr2k_lower(buf: np.ndarray, n: int, a: np.ndarray, b: np.ndarray, alpha: float) -> None:
    """``buf[:n, :n] += alpha * (a @ b.T + b @ a.T)`` on the row-major lower triangle, in place."""
    _check(buf, n, a, b)
    k = a.shape[1]
    if b.shape[1] != k:
        raise ValueError("factors must have the same number of columns")
    if n == 0 or k == 0:
        return
    if _dsyr2k is None:
        ab = a @ b.T
        buf[:n, :n] += alpha * (ab + ab.T)
        return
    ld = ctypes.c_int(buf.shape[1])
    kk = ctypes.c_int(k)
    _dsyr2k(b"U", b"T", ctypes.byref(ctypes.c_int(n)), ctypes.byref(kk),
            ctypes.byref(ctypes.c_double(alpha)), _ptr(a), ctypes.byref(kk), _ptr(b), ctypes.byref(kk),
            ctypes.byref(_ONE), _ptr(buf), ctypes.byref(ld))
