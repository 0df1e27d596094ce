"""float32 tanh for numba kernels, shared by the training kernel (``agents.kernels``) and the loss
grids (``analysis.fastgrid``): one definition, so that both compute the same function."""

from __future__ import annotations

import numpy as np
from numba import njit

#: Beyond ±this, float32 tanh is ±1 to within rounding; the rational function is clamped there.
TANH_CLAMP = np.float32(7.90531110763549805)


@njit(inline="always", cache=True, fastmath={"reassoc", "contract"}, error_model="numpy")
def tanh32(x):
    """float32 tanh as Eigen (and XLA on CPU) computes it: a [13/6] rational function, within 6.5 ulp
    of the exact value, and branch-free so that a layer's activations vectorise (libm's ``tanhf``
    does not, and would dominate a kernel's time)."""
    x = min(max(x, -TANH_CLAMP), TANH_CLAMP)
    x2 = x * x
    p = x2 * np.float32(-2.76076847742355e-16) + np.float32(2.00018790482477e-13)
    p = x2 * p + np.float32(-8.60467152213735e-11)
    p = x2 * p + np.float32(5.12229709037114e-08)
    p = x2 * p + np.float32(1.48572235717979e-05)
    p = x2 * p + np.float32(6.37261928875436e-04)
    p = x2 * p + np.float32(4.89352455891786e-03)
    q = x2 * np.float32(1.19825839466702e-06) + np.float32(1.18534705686654e-04)
    q = x2 * q + np.float32(2.26843463243900e-03)
    q = x2 * q + np.float32(4.89352518554385e-03)
    return x * p / q
