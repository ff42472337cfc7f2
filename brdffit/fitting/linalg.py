"""Small dense symmetric positive definite solves: no LAPACK in the compiled code.

The systems here are tiny (P <= ~12 parameters, K <= 6 colour parameters).
The colour systems of variable projection (:func:`cholesky`, :func:`cho_solve`)
are unrolled elementwise arithmetic that fuses with the rest of a step, where a
batched LAPACK call per pattern and channel measured slower on the CPU; the
parameter systems (:func:`spd_solve`, :func:`spd_inverse`) are a loop of P
vector eliminations, which compiles in a fraction of the time of an unrolled
P x P factorization.  A compiled executable without LAPACK custom calls can be
loaded from disk (:mod:`brdffit.aot`) without first importing scipy to
register LAPACK's kernels (0.1 s of a cold start).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

#: smallest pivot^2 of the Cholesky factor: a direction the data do not determine gets a huge, finite variance
PIVOT = 1e-300


def cholesky(a):
    """Lower Cholesky factor of small SPD matrices (..., K, K; K static), as nested lists of arrays (...):
    elementwise arithmetic, so that a stack of matrices (every candidate and draw of a plan) is one pass."""
    k = a.shape[-1]
    chol = [[None] * k for _ in range(k)]
    for i in range(k):
        for j in range(i + 1):
            v = a[..., i, j] - sum(chol[i][m] * chol[j][m] for m in range(j))
            chol[i][j] = jnp.sqrt(jnp.maximum(v, PIVOT)) if i == j else v / chol[j][j]
    return chol


def cho_solve(chol, b):
    """Solve (L L') x = b with the factor of :func:`cholesky`."""
    return jnp.stack(cho_solve_rows(chol, b))


def cho_solve_rows(chol, b) -> list:
    """:func:`cho_solve` with ``b`` and the solution as lists of K arrays (...), for stacked factors."""
    k = len(chol)
    y = []
    for i in range(k):
        y.append((b[i] - sum(chol[i][m] * y[m] for m in range(i))) / chol[i][i])
    x = [None] * k
    for i in reversed(range(k)):
        x[i] = (y[i] - sum(chol[m][i] * x[m] for m in range(i + 1, k))) / chol[i][i]
    return x


def _gauss_jordan(a, b):
    """Solve a x = b (b: (P,) or (P, K)) for SPD a by Gauss-Jordan elimination without pivoting (stable for
    SPD matrices); a pivot below PIVOT^(1/2) is clamped, as in :func:`cholesky`."""
    p = a.shape[0]

    def eliminate(i, ab):
        a, b = ab
        piv = jnp.maximum(a[i, i], PIVOT ** 0.5)
        row, rb = a[i] / piv, b[i] / piv
        col = a[:, i].at[i].set(0.0)
        a = (a - col[:, None] * row[None, :]).at[i].set(row)
        b = (b - (col[:, None] * rb[None] if b.ndim == 2 else col * rb)).at[i].set(rb)
        return a, b

    return jax.lax.fori_loop(0, p, eliminate, (a, b))[1]


def spd_solve(a, b):
    """Solve a x = b for a small symmetric positive definite a."""
    return _gauss_jordan(a, b)


def spd_inverse(a):
    """The inverse of a small symmetric positive definite a."""
    return _gauss_jordan(a, jnp.eye(a.shape[-1], dtype=a.dtype))
