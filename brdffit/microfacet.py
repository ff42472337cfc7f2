"""Microfacet distributions and their Smith masking-shadowing, in one place.

Both distributions are anisotropic with roughnesses (ax, ay) along the
tangent and bitangent.  The masking-shadowing term is returned folded with
the microfacet denominator, ``V = G2 / (4 cos_i cos_o)``, which stays finite
at grazing angles where G2 and the cosines both vanish.

References
----------
Walter, Marschner, Li, Torrance 2007, "Microfacet models for refraction
through rough surfaces", eq. 33 (GGX D) and eq. 25 (Beckmann D).
Heitz 2014, "Understanding the masking-shadowing function in
microfacet-based BRDFs", eq. 99 (height-correlated G2 = 1 / (1 + L(wi) + L(wo))),
eq. 72 (Beckmann Lambda), eq. 86 (GGX Lambda), section 5.3 (anisotropy).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
from jax.scipy.special import erfc

from .geometry import Local
from .safe import safe_exp_neg, safe_sqrt, tiny

SQRT_PI = math.sqrt(math.pi)


def ggx_d(g: Local, ax, ay):
    """Anisotropic GGX (Trowbridge-Reitz) normal distribution D(h)."""
    t = (g.hx / ax) ** 2 + (g.hy / ay) ** 2 + g.hz**2
    return 1.0 / (math.pi * ax * ay * t * t)


def ggx_v(g: Local, ax, ay):
    """Height-correlated Smith G2 / (4 cos_i cos_o) for GGX.

    With S(w) = sqrt(cos^2 + ax^2 x^2 + ay^2 y^2) = cos (1 + 2 Lambda(w)),
    G2 / (4 ci co) = 1 / (2 (co S(wi) + ci S(wo))).
    """
    si = safe_sqrt(g.ci**2 + (ax * g.ix) ** 2 + (ay * g.iy) ** 2)
    so = safe_sqrt(g.co**2 + (ax * g.ox) ** 2 + (ay * g.oy) ** 2)
    return 0.5 / (g.co * si + g.ci * so)


def beckmann_d(g: Local, ax, ay):
    """Anisotropic Beckmann normal distribution D(h)."""
    w = 1.0 / g.hz**2  # split 1 / hz^4 so that no squared denominator underflows (see safe.py)
    e = ((g.hx / ax) ** 2 + (g.hy / ay) ** 2) * w
    return safe_exp_neg(e) * w * w / (math.pi * ax * ay)


def beckmann_lambda(x, y, cos, ax, ay):
    """Smith Lambda for Beckmann: (exp(-a^2) / (a sqrt(pi)) - erfc(a)) / 2, a = 1 / (alpha tan theta)."""
    r = safe_sqrt((ax * x) ** 2 + (ay * y) ** 2)  # alpha(phi) sin(theta)
    ok = r > tiny(r)
    a = cos / jnp.where(ok, r, 1.0)
    a = jnp.minimum(a, 30.0)  # Lambda(30) underflows to 0 in float64 already
    lam = 0.5 * (safe_exp_neg(a * a) / (a * SQRT_PI) - erfc(a))
    return jnp.where(ok, jnp.maximum(lam, 0.0), 0.0)


def beckmann_v(g: Local, ax, ay):
    """Height-correlated Smith G2 / (4 cos_i cos_o) for Beckmann."""
    li = beckmann_lambda(g.ix, g.iy, g.ci, ax, ay)
    lo = beckmann_lambda(g.ox, g.oy, g.co, ax, ay)
    c = g.ci * g.co
    return 0.25 / (c + c * li + c * lo)


def schlick_ggx_v(g: Local, roughness):
    """Schlick-GGX G / (4 cos_i cos_o) with k = (roughness + 1)^2 / 8 (Karis 2013).

    G1(c) = c / (c (1 - k) + k); the cosines cancel against the denominator.
    """
    k = (roughness + 1.0) ** 2 / 8.0
    return 0.25 / ((g.ci * (1.0 - k) + k) * (g.co * (1.0 - k) + k))


def ggx_d_isotropic_remapped(g: Local, roughness):
    """GGX D with alpha = roughness^2 (de Vries 2017, after Karis 2013).

    The textbook denominator (n.h)^2 (alpha^2 - 1) + 1 is rewritten as
    (hx^2 + hy^2) + hz^2 alpha^2, identical in exact arithmetic but free of
    the cancellation that makes it 0 in float32 for alpha^2 < 1e-7.
    """
    a2 = roughness**4
    # q = ((n.h)^2 (a2 - 1) + 1) / a2; a product with 1 / a2 rather than a quotient by a2, so that
    # the backward pass never divides a large cotangent by a2^2 (which overflows float32).
    q = (g.hx**2 + g.hy**2) * (1.0 / a2) + g.hz**2
    return 1.0 / (math.pi * a2 * q * q)
