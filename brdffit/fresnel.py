"""Fresnel reflectance terms.

Schlick 1994, "An inexpensive BRDF model for physically-based rendering",
eq. 15: F = f0 + (1 - f0) (1 - cos)^5.
Conductor: the exact unpolarized Fresnel reflectance of a complex index
eta + i k, in the real-valued form of Born and Wolf, "Principles of Optics",
section 14.2 (as written out in pbrt-v3, section 8.2.1, FrConductor).
The conductors of one normal reflectance (the family that Gulbrandsen 2014,
"Artist friendly metallic Fresnel", JCGT 3(4), parametrizes by an edge tint):
:func:`iso_f0`.
"""

from __future__ import annotations

import numpy as np

from .safe import clamp01, safe_sqrt


def schlick_weight(cos):
    """(1 - cos)^5, the part of Schlick's Fresnel that does not depend on f0."""
    m = 1.0 - clamp01(cos)
    m2 = m * m
    return m2 * m2 * m


def schlick(f0, cos):
    return f0 + (1.0 - f0) * schlick_weight(cos)


def conductor(eta, k, cos):
    """Unpolarized Fresnel reflectance of a conductor with complex IOR eta + i k."""
    c = clamp01(cos)
    c2 = c * c
    s2 = 1.0 - c2
    e2, k2 = eta * eta, k * k
    t0 = e2 - k2 - s2
    a2pb2 = safe_sqrt(t0 * t0 + 4.0 * e2 * k2)
    a = safe_sqrt(0.5 * (a2pb2 + t0))
    t1 = a2pb2 + c2
    t2 = 2.0 * a * c
    rs = (t1 - t2) / (t1 + t2)
    t3 = c2 * a2pb2 + s2 * s2
    t4 = t2 * s2
    rp = rs * (t3 - t4) / (t3 + t4)
    return 0.5 * (rp + rs)


def iso_f0(r, k):
    """The two indices eta of a conductor with normal-incidence reflectance ``r`` and extinction ``k``.

    R0 = ((eta - 1)^2 + k^2) / ((eta + 1)^2 + k^2) = r solved for eta:
    (1 - r) eta^2 - 2 (1 + r) eta + (1 - r)(1 + k^2) = 0, real for k <= 2 sqrt(r) / (1 - r).
    Over k this traces every conductor of the same f0 (the family Gulbrandsen 2014
    parametrizes by an edge tint).  numpy, for the fitter's starts; returns (eta_low, eta_high).
    """
    r = np.clip(np.asarray(r, float), 1e-6, 1.0 - 1e-6)
    k = np.minimum(np.asarray(k, float), 2.0 * np.sqrt(r) / (1.0 - r))
    disc = np.sqrt(np.maximum((1.0 + r) ** 2 - (1.0 - r) ** 2 * (1.0 + k * k), 0.0))
    return ((1.0 + r) - disc) / (1.0 - r), ((1.0 + r) + disc) / (1.0 - r)
