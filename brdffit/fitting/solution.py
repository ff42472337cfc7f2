"""What every solver returns: one :class:`Solution` and a :class:`RESULTS` code that carries its message.

As in optimistix (``Solution`` and ``RESULTS``): each backend maps its own
status into :class:`RESULTS` once, where it is written; nothing downstream
switches on a solver's name.  A code says how the *solver* ended; whether the
fit is at an optimum that explains the data is decided from the data as well
(:mod:`brdffit.fitting.api`).
"""

from __future__ import annotations

import enum
from typing import Any, NamedTuple

from jax import export


class RESULTS(enum.IntEnum):
    """How a solver ended.  ``RESULTS(code).message`` says it in words; ``.converged`` whether it is a success."""

    RUNNING = 0
    FTOL = 1
    XTOL = 2
    GTOL = 3
    PRECISION = 4
    SUCCESSFUL = 5
    MAX_STEPS = 6
    STALLED = 7
    NONFINITE = 8
    FAILED = 9

    @property
    def message(self) -> str:
        return _MESSAGES[self]

    @property
    def converged(self) -> bool:
        return self in (RESULTS.FTOL, RESULTS.XTOL, RESULTS.GTOL, RESULTS.PRECISION, RESULTS.SUCCESSFUL)


_MESSAGES = {
    RESULTS.RUNNING: "still running",
    RESULTS.FTOL: "converged (relative reduction of the cost below ftol)",
    RESULTS.XTOL: "converged (step below xtol)",
    RESULTS.GTOL: "converged (gradient below gtol)",
    RESULTS.PRECISION: "converged (at a stationary point: no further decrease at machine precision)",
    RESULTS.SUCCESSFUL: "converged (the backend's own convergence test)",
    RESULTS.MAX_STEPS: "stopped at the step limit",
    RESULTS.STALLED: "stalled (no decrease possible, but the gradient is not small)",
    RESULTS.NONFINITE: "the cost or the parameters are not finite",
    RESULTS.FAILED: "the backend reported a failure",
}


class Solution(NamedTuple):
    """A solver's answer: parameters, cost ``1/2 sum r^2``, steps taken and a :class:`RESULTS` code.

    Fields are arrays (batched along leading axes when the solve is vmapped).
    """

    x: Any
    cost: Any
    steps: Any
    result: Any


# exported modules (brdffit.aot) return Solutions: jax.export must know how to write the tuple
try:
    export.register_namedtuple_serialization(Solution, serialized_name="brdffit.Solution")
except ValueError:  # registered already (a reload)
    pass
