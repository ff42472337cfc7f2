"""Fitting: the problem, variable projection, the box LM, starts, uncertainty, backends, and the entry points.

Modules, each one idea, depending only downward::

    problem      Spec, padded data, losses, residuals, the loss-scale rule, the sample-count check
    varpro       the colour parameters solved exactly (Golub-Pereyra)
    solution     Solution and RESULTS: what every solver returns
    lm           the box-constrained Levenberg-Marquardt (named state)
    starts       unit box, space-filling design, data-driven guess
    uncertainty  covariance, bounds, identifiability (compiled), and their words
    solvers      the compiled functions, kept per spec and shape (and on disk)
    backends     optimistix, jaxopt, nlopt, scipy as thin adapters
    search       the default fit's global search: scan, candidates, adaptive starts (one SearchState)
    api          fit and compare, the options checked once
    batch        fit_batch: the same search, phase by phase for a chunk of sets, vmapped

The default solver (``auto``) is variable projection when the model has
affine colour parameters and the loss keeps them affine (``wls``,
``cosine``); other cases run the same Levenberg-Marquardt over all
parameters (``lm``).  Every backend of the stack is available by name; all
return a :class:`~brdffit.results.FitResult`.
"""

from ..results import FitResult
from .api import OPTIMIZERS, compare, fit, result_of
from .batch import fit_batch
from .problem import LOSSES, Spec, check_enough_samples, default_loss_scale, predict, prepare_data, residuals
from .search import method_for
from .solution import RESULTS, Solution
from .starts import initial_guess

__all__ = ["FitResult", "LOSSES", "OPTIMIZERS", "RESULTS", "Solution", "Spec", "check_enough_samples", "compare",
           "default_loss_scale", "fit", "fit_batch", "initial_guess", "method_for", "predict", "prepare_data",
           "residuals", "result_of"]
