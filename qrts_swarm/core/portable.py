"""sin, cos and arctan2 with the same bits on every x86-64 CPU, for float64 arrays of any shape and strides.

numpy's float64 arctan2 (and exp, log, power, ...) runs other kernels on AVX-512 (SIMD approximations) than on
AVX2 (the C library's functions), an ulp apart now and then: the same seed moved the robots differently on the
two, and the tables' hash differed (docs/design.md, "The same bits on every CPU"). These are numba's loops over
the C library's functions, which no CPU feature reroutes (numba here has no SVML, so it never vectorises them).
Each returns a new array. Compiled functions, not numba ufuncs: numba 0.6x's two-input ufunc writes a strided
`out=` to the wrong places.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def sin(x):
    return np.sin(x)


@numba.njit(cache=True, nogil=True)
def cos(x):
    return np.cos(x)


@numba.njit(cache=True, nogil=True)
def arctan2(y, x):
    return np.arctan2(y, x)
