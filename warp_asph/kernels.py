"""SPH smoothing kernel: the cubic B-spline with compact support h (SPEC 5, "Kernel").

One code path for 2-D and 3-D: every position is a ``wp.vec3`` (z = 0 in 2-D)
and the dimension is a run-time ``int`` argument, so the same kernels serve
both.  ``h`` is always the *support radius* of the pair (W = 0 for r >= h),
never a global constant: adaptive SPH has one h per particle and uses the
symmetric pair support h_ij = (h_i + h_j) / 2 (SPEC 1).

With q = r / h and f(q) = 6 (q^3 - q^2) + 1 for q <= 1/2, 2 (1 - q)^3 for
1/2 < q <= 1:

    W(r, h)     = sigma_d / h^d * f(q)
    dW/dr       = sigma_d / h^(d+1) * f'(q)
    dW/dh       = -sigma_d / h^(d+1) * (d f(q) + q f'(q))

sigma_2 = 40 / (7 pi), sigma_3 = 8 / pi (so that the integral of W is 1).
The numpy twins at the end are used by tests, tools and setup code only.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

SIGMA_2D = 40.0 / (7.0 * math.pi)
SIGMA_3D = 8.0 / math.pi

#: eta of SPEC (1), h = eta (m / rho_0)^(1/d): about 20 neighbours in 2-D, 45 in 3-D.
ETA = {2: 2.5, 3: 2.2}


@wp.func
def kernel_sigma(dim: int) -> float:
    if dim == 2:
        return 40.0 / (7.0 * wp.pi)
    return 8.0 / wp.pi


@wp.func
def kernel_hpow(h: float, dim: int) -> float:
    """h^d."""
    if dim == 2:
        return h * h
    return h * h * h


@wp.func
def _f(q: float) -> float:
    if q <= 0.5:
        return 6.0 * (q * q * q - q * q) + 1.0
    if q <= 1.0:
        t = 1.0 - q
        return 2.0 * t * t * t
    return 0.0


@wp.func
def _df(q: float) -> float:
    if q <= 0.5:
        return 18.0 * q * q - 12.0 * q
    if q <= 1.0:
        t = 1.0 - q
        return -6.0 * t * t
    return 0.0


@wp.func
def kernel_w(r: float, h: float, dim: int) -> float:
    """W(r, h): the smoothing kernel, support radius h."""
    return kernel_sigma(dim) / kernel_hpow(h, dim) * _f(r / h)


@wp.func
def kernel_grad_coef(r: float, h: float, dim: int) -> float:
    """(dW/dr) / r, so that grad_i W = xij * kernel_grad_coef(r, h, dim) (also the scalar the sweeps may keep per pair)."""
    if r < 1.0e-9 * h or r >= h:
        return 0.0
    return kernel_sigma(dim) / (kernel_hpow(h, dim) * h) * _df(r / h) / r


@wp.func
def kernel_grad_w(xij: wp.vec3, r: float, h: float, dim: int) -> wp.vec3:
    """grad_i W(|x_i - x_j|, h) for xij = x_i - x_j, r = |xij|."""
    return xij * kernel_grad_coef(r, h, dim)


#: q = r / h of the cubic spline's steepest point (f'(1/3) = -2, its minimum)
PAIRING_Q = wp.constant(1.0 / 3.0)


@wp.func
def pairing_coef(r: float, h: float, dim: int) -> float:
    """(|dW/dr|_max - |dW/dr|) / r for r < h / 3, else 0: what the pressure gradient of a pair
    closer than the kernel's steepest point lacks against a gradient held at its maximum
    there (Thomas & Couchman 1992).  iisph.advect_kernel adds that share as an explicit
    repulsion, so that compressed particles do not pair up (the exact gradient falls to 0 at
    r = 0, and a pair that comes closer repels less and less)."""
    if r < 1.0e-9 * h or r >= PAIRING_Q * h:
        return 0.0
    q = r / h
    return kernel_sigma(dim) / (kernel_hpow(h, dim) * h) * (2.0 + _df(q)) / r


@wp.func
def kernel_dw_dh(r: float, h: float, dim: int) -> float:
    """Partial derivative of W(r, h) with respect to the support radius h."""
    q = r / h
    return -kernel_sigma(dim) / (kernel_hpow(h, dim) * h) * (float(dim) * _f(q) + q * _df(q))


@wp.func
def pair_support(hi: float, hj: float) -> float:
    """Symmetric pair support h_ij = (h_i + h_j) / 2 (SPEC 1): keeps pair forces antisymmetric."""
    return 0.5 * (hi + hj)


# ---------------------------------------------------------------------------
# numpy twins (setup, tests, tools; never inside a step)
# ---------------------------------------------------------------------------


def sigma_np(dim: int) -> float:
    return SIGMA_2D if dim == 2 else SIGMA_3D


def _f_np(q):
    q = np.asarray(q, dtype=np.float64)
    return np.where(q <= 0.5, 6.0 * (q**3 - q**2) + 1.0, np.where(q <= 1.0, 2.0 * (1.0 - q) ** 3, 0.0))


def _df_np(q):
    q = np.asarray(q, dtype=np.float64)
    return np.where(q <= 0.5, 18.0 * q**2 - 12.0 * q, np.where(q <= 1.0, -6.0 * (1.0 - q) ** 2, 0.0))


def w_np(r, h, dim: int):
    """W(r, h) in float64 numpy."""
    h = np.asarray(h, dtype=np.float64)
    return sigma_np(dim) / h**dim * _f_np(np.asarray(r, dtype=np.float64) / h)


def dw_dr_np(r, h, dim: int):
    h = np.asarray(h, dtype=np.float64)
    return sigma_np(dim) / h ** (dim + 1) * _df_np(np.asarray(r, dtype=np.float64) / h)


def support_radius(mass, rest_density: float, dim: int, eta: float | None = None):
    """SPEC (1) with rho_0: h = eta (m / rho_0)^(1/d)."""
    eta = ETA[dim] if eta is None else eta
    return eta * (np.asarray(mass, dtype=np.float64) / rest_density) ** (1.0 / dim)
