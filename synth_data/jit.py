"""Shared pieces of the compiled (numba) kernels: the decorator they all use and a fused multiply-add.

Kernels are compiled on first call and cached on disk (``cache=True``, in ``__pycache__``), so a new
process loads them instead of compiling. Floating point follows IEEE semantics (``error_model="numpy"``:
division by zero gives inf or nan, as in numpy) and no fast-math, so that a kernel does the same float32
and float64 operations, in the same order, as the numpy code it replaces and gives the same bits.
"""

from __future__ import annotations

import numba
from numba import types
from numba.extending import intrinsic

__all__ = ["fma32", "kernel"]


def kernel(fn):
    """Compile ``fn`` with numba: nopython, cached on disk, numpy's division semantics, no fast-math."""
    return numba.njit(cache=True, error_model="numpy", nogil=True)(fn)


@intrinsic
def fma32(typingctx, a, b, c):
    """a * b + c (float32) rounded once (LLVM's fma): what OpenCV's and OpenBLAS's SIMD kernels compute."""
    sig = types.float32(types.float32, types.float32, types.float32)

    def codegen(context, builder, signature, args):
        return builder.fma(*args)

    return sig, codegen
