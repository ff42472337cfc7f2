"""Safe math: the one place for numerical guards.

A second rule: no denominator may fall below ~1e-19, because the derivative of
1/y forms 1/y^2, which overflows float32 there and turns 0 * inf into NaN.
Long products in denominators (``a hz^4``) are therefore split into factors.

Every guard uses the "double-where" pattern: the unsafe operation is fed a
harmless substitute where the mask is false, and the result is selected with
a second ``where``.  A single ``where`` is not enough in JAX, because the
gradient of the branch that was not taken is still computed and multiplied by
zero, and ``0 * inf`` is NaN.
"""

from __future__ import annotations

import jax.numpy as jnp

#: Smallest cosine treated as above the horizon. Below it the BRDF is 0.
COS_EPS = 1e-12


def tiny(x):
    """A small positive number that is representable and harmless in x's dtype."""
    return float(jnp.finfo(jnp.result_type(x, jnp.float32)).tiny) ** 0.5


def safe_sqrt(x):
    """sqrt(max(x, 0)) with a finite gradient at and below 0 (gradient 0 there)."""
    ok = x > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1.0)), 0.0)


def safe_div(a, b, fallback=0.0):
    """a / b where |b| > tiny, ``fallback`` elsewhere, with finite gradients.

    The threshold keeps b^2 (which the reciprocal's derivative forms) representable.
    """
    ok = jnp.abs(b) > tiny(b)
    return jnp.where(ok, a / jnp.where(ok, b, 1.0), fallback)


def safe_pow(x, e):
    """max(x, 0) ** e for e >= 0, finite in value and gradient (in x and e).

    ``0 ** e`` is 0 for e > 0 and 1 for e = 0 (the limit of a lobe whose
    exponent goes to 0).  The gradient in e, ``x**e log x``, is 0 at x = 0.
    """
    ok = x > tiny(x)
    xs = jnp.where(ok, x, 1.0)
    return jnp.where(ok, jnp.exp(e * jnp.log(xs)), jnp.where(e == 0, 1.0, 0.0))


def safe_exp_neg(x):
    """exp(-x) for x >= 0, clamped so that huge arguments give 0, not NaN gradients."""
    return jnp.exp(-jnp.minimum(x, 1e4))


def clamp01(x):
    return jnp.clip(x, 0.0, 1.0)
