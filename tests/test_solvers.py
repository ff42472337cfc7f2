"""The fitting package's parts on problems with known answers: the box least squares, the LM, the status codes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import lsq_linear

from brdffit import fitting, synth
from brdffit.fitting import varpro
from brdffit.fitting.lm import levenberg_marquardt
from brdffit.fitting.solution import RESULTS


def _box(k, rng):
    a = rng.normal(size=(3 * k, k))
    y = rng.normal(size=3 * k) * 2.0
    lo = rng.uniform(-1.0, 0.0, k)
    hi = lo + rng.uniform(0.2, 1.5, k)
    return a, y, lo, hi


@pytest.mark.parametrize("k", [1, 2, 3, 4, 6])
def test_box_lstsq_matches_an_independent_solver(k):
    """Active-set enumeration = scipy's bounded least squares (BVLS), on random problems, many on a bound."""
    rng = np.random.default_rng(k)
    solve = jax.jit(lambda g, r, c, lo, hi: varpro.box_lstsq(g, r, c, lo, hi, jnp.asarray(varpro.patterns(k))))
    on_bound = 0
    for _ in range(20):
        a, y, lo, hi = _box(k, rng)
        c = np.asarray(solve(a.T @ a, a.T @ y, y @ y, lo, hi))
        ref = lsq_linear(a, y, bounds=(lo, hi), method="bvls", tol=1e-14).x
        np.testing.assert_allclose(c, ref, atol=1e-9)
        on_bound += int(np.any(np.isclose(c, lo) | np.isclose(c, hi)))
    assert on_bound >= 5  # the constrained cases are exercised, not just the free optimum


def test_box_lstsq_beats_every_point_of_a_dense_grid():
    """Brute force: no point of a 201 x 201 grid of the box has a lower cost than the solution."""
    rng = np.random.default_rng(7)
    pats = jnp.asarray(varpro.patterns(2))
    for _ in range(5):
        a, y, lo, hi = _box(2, rng)
        c = np.asarray(varpro.box_lstsq(a.T @ a, a.T @ y, y @ y, lo, hi, pats))
        g0, g1 = np.meshgrid(np.linspace(lo[0], hi[0], 201), np.linspace(lo[1], hi[1], 201))
        pts = np.stack([g0.ravel(), g1.ravel()], 1)
        grid_cost = np.sum((pts @ a.T - y) ** 2, axis=1)
        assert np.sum((a @ c - y) ** 2) <= grid_cost.min() + 1e-12
        assert np.all((c >= lo - 1e-12) & (c <= hi + 1e-12))


def _rosenbrock(x):
    return jnp.stack([10.0 * (x[1] - x[0] ** 2), 1.0 - x[0]])


def test_lm_solves_rosenbrock_from_the_textbook_start():
    """More, Garbow, Hillstrom 1981, problem 1: from (-1.2, 1) to (1, 1), cost 0."""
    sol = jax.jit(lambda x0: levenberg_marquardt(lambda x: _rosenbrock(x), x0, -jnp.full(2, 10.0),
                                                 jnp.full(2, 10.0), max_steps=200))(jnp.array([-1.2, 1.0]))
    np.testing.assert_allclose(np.asarray(sol.x), [1.0, 1.0], atol=1e-8)
    assert float(sol.cost) < 1e-20 and RESULTS(int(sol.result)).converged


def test_lm_does_not_call_a_creeping_stop_converged():
    """A heavily damped solve along a curved valley (Rosenbrock scaled by 1e4, from (0.5, -1)) took tiny steps
    and passed the cost-reduction test 5.8e6 above the optimum, reported as converged.  The Gauss-Newton model
    there still promises most of the cost: the damping is reset, and a solve that cannot finish says so."""
    fun = lambda x: jnp.stack([1e4 * (x[1] - x[0] ** 2), 1.0 - x[0]])  # noqa: E731
    sol = jax.jit(lambda x0: levenberg_marquardt(fun, x0, -jnp.full(2, 5.0), jnp.array([5.0, 25.0]),
                                                 max_steps=200))(jnp.array([0.5, -1.0]))
    assert float(sol.cost) > 1.0  # not solved in 200 steps ...
    assert not RESULTS(int(sol.result)).converged  # ... and not called converged


def test_lm_stops_on_a_bound_and_reports_why():
    """min (x - 3)^2 + (y + 1)^2 over x <= 2, y >= 0: the optimum is the corner (2, 0), reached exactly."""
    fun = lambda x: jnp.stack([x[0] - 3.0, x[1] + 1.0])  # noqa: E731
    sol = levenberg_marquardt(fun, jnp.array([0.5, 1.0]), jnp.array([-5.0, 0.0]), jnp.array([2.0, 5.0]))
    np.testing.assert_allclose(np.asarray(sol.x), [2.0, 0.0], atol=1e-12)
    assert int(sol.steps) <= 10 and RESULTS(int(sol.result)).converged


def test_lm_status_codes():
    lo, hi = -jnp.full(2, 10.0), jnp.full(2, 10.0)
    one = levenberg_marquardt(_rosenbrock, jnp.array([-1.2, 1.0]), lo, hi, max_steps=1)
    assert RESULTS(int(one.result)) is RESULTS.MAX_STEPS and not RESULTS.MAX_STEPS.converged
    bad = levenberg_marquardt(lambda x: x * jnp.nan, jnp.array([1.0, 1.0]), lo, hi)
    assert RESULTS(int(bad.result)) is RESULTS.NONFINITE and int(bad.steps) == 0


def test_every_result_has_a_message_and_exactly_the_successes_converge():
    for r in RESULTS:
        assert r.message and isinstance(r.message, str)
    assert {r for r in RESULTS if r.converged} == {RESULTS.FTOL, RESULTS.XTOL, RESULTS.GTOL, RESULTS.PRECISION,
                                                   RESULTS.SUCCESSFUL}
    assert not RESULTS.STALLED.converged  # a stall with a gradient that is not small is no optimum


def test_fit_result_maps_the_solver_status_for_every_backend():
    """A step limit of 1 is never an optimum: every backend's own status must say so, through RESULTS."""
    s, _ = synth.generate("cook_torrance", {"kd": 0.3, "f0": 0.05, "roughness": 0.4}, "hemisphere", seed=0,
                          noise=synth.Instrument(gain=0.01, floor=1e-3), n=300)
    for optimizer in ("lm", "optimistix-lm", "scipy-trf"):
        r = fitting.fit(s, "cook_torrance", optimizer=optimizer, max_steps=1, x0={"roughness": 0.9})
        assert not r.converged and r.result in ("MAX_STEPS", "FAILED"), (optimizer, r.result)
        done = fitting.fit(s, "cook_torrance", optimizer=optimizer)
        assert done.converged and RESULTS[done.result].converged, (optimizer, done.result)


def test_solver_state_is_named():
    from brdffit.fitting.lm import LMState

    assert LMState._fields == ("x", "cost", "g", "a", "aux", "lam", "nu", "result", "step", "reset")


def _import_graph():
    """brdffit's modules and the brdffit modules each imports (anywhere in it, lazy imports too)."""
    import ast
    import pathlib

    root = pathlib.Path(fitting.__file__).parent.parent
    graph = {}
    for path in root.rglob("*.py"):
        parts = path.relative_to(root.parent).with_suffix("").parts
        mod = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        package = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level:
                base = package[: len(package) - node.level + 1]
                if node.module:
                    deps.add(".".join(base + [node.module]))
                else:
                    deps.update(".".join(base + [a.name]) for a in node.names)
        graph[mod] = deps
    mods = set(graph)

    def known(d):
        while d and d not in mods:
            d = d.rpartition(".")[0]
        return d

    # a package's __init__ that re-exports its own modules is not a cycle with them
    return {m: {known(d) for d in ds} - {"", m} - {x for x in mods if x.startswith(m + ".")}
            for m, ds in graph.items()}


def test_no_import_cycles():
    graph = _import_graph()
    reach = {}
    for m in graph:
        seen, todo = set(), list(graph[m])
        while todo:
            x = todo.pop()
            if x not in seen:
                seen.add(x)
                todo.extend(graph.get(x, ()))
        reach[m] = seen
    cycles = sorted({tuple(sorted((a, b))) for a in graph for b in reach[a] if a in reach.get(b, ())})
    assert not cycles, cycles
    assert {"brdffit.fitting.problem", "brdffit.results", "brdffit.models"} <= reach["brdffit.fitting.api"]


@pytest.mark.parametrize("model", __import__("brdffit.sweep", fromlist=["models"]).models())
def test_a_compressed_jacobian_equals_the_full_one(model):
    """One tangent per parameter (problem.jacobian_groups) gives every entry of the plain Jacobian, for every
    built-in model and sum in 3 channels, over all parameters (lm, the summary) and over the iterated ones of
    variable projection: channel c of the model depends on channel c of each colour parameter alone."""
    from brdffit.fitting.lm import jacobian_rows, normal_equations
    from brdffit.fitting.problem import Spec, jacobian_groups, prepare_data, residuals
    from brdffit.models import get_model

    spec = Spec(get_model(model), 3, "wls")
    layout = spec.layout
    rng = np.random.default_rng(0)
    s, _ = synth.generate("lambert", {"albedo": [0.3, 0.4, 0.5]}, "hemisphere", seed=1, n=64)
    d = {k: jnp.asarray(v) for k, v in prepare_data(s, "wls", 64).items()}
    x = jnp.asarray(layout.lower + rng.uniform(0.1, 0.9, layout.size) * (layout.upper - layout.lower))
    groups = jacobian_groups(spec)
    assert groups is not None and len(groups[0]) == len(spec.model.params) < layout.size
    fun = lambda z: (residuals(spec, z, d), ())  # noqa: E731
    full = jax.jacfwd(lambda z: residuals(spec, z, d))(x).T

    def expand(rows, groups):  # each entry's column: its group's row, in the channels of the entry's mask
        _, group, mask = groups
        return (rows.reshape(len(rows), -1, 3)[group] * mask[:, None, :]).reshape(len(group), -1)

    r, _, compressed = jacobian_rows(fun, x, groups)
    np.testing.assert_allclose(expand(compressed, groups), full, rtol=1e-12, atol=1e-12 * float(jnp.abs(full).max()))
    # and the normal equations from the compressed rows equal [r J]'[r J] of the plain Jacobian
    z = jnp.concatenate([r[None], full])
    want = z @ z.T
    np.testing.assert_allclose(normal_equations(jnp.concatenate([r[None], compressed]), groups), want, rtol=1e-10,
                               atol=1e-12 * float(jnp.abs(want).max()))
    if varpro.can_project(spec) and varpro.split(spec).channel_theta:
        idx = np.array(varpro.split(spec).theta_idx)
        g = jacobian_groups(spec, idx)
        def f(t):  # the solve's residuals keep their (N, C) shape: flattened, sample-major, as the groups read them
            r, cols = varpro.residuals_and_colours(spec, t, d)
            return r.ravel(), cols

        full = jax.jacfwd(lambda t: f(t)[0])(x[idx]).T
        np.testing.assert_allclose(expand(jacobian_rows(f, x[idx], g)[2], g), full, rtol=1e-10,
                                   atol=1e-10 * float(jnp.abs(full).max()))


def test_the_projected_summary_equals_the_full_jacobians():
    """The summary of a model affine in its projected colours takes J'J from the basis rows and their shape
    derivatives (uncertainty._projected_normal), not from the full model's Jacobian: the same matrix and
    prediction, for every built-in model and sum it serves (in 1 and 3 channels by turns), at random parameters
    on masked data with sigmas."""
    from brdffit.fitting import uncertainty
    from brdffit.fitting.problem import Spec, predict, prepare_data, residuals
    from brdffit.models import get_model
    from brdffit.samples import SampleSet

    rng = np.random.default_rng(5)
    wi, wo = (rng.normal(size=(300, 3)) for _ in range(2))
    for v in (wi, wo):
        v[:, 2] = np.abs(v[:, 2])
        v /= np.linalg.norm(v, axis=1)[:, None]
    data = {}
    for c in (1, 3):
        values = rng.uniform(0.05, 2.0, (300, c))
        s = SampleSet(wi, wo, values, sigma=0.03 * values, mask=rng.uniform(size=values.shape) > 0.1)
        data[c] = {k: jnp.asarray(v) for k, v in prepare_data(s, "wls", 320).items()}
    served = set()
    for i, model in enumerate(__import__("brdffit.sweep", fromlist=["models"]).models()):
        c = (1, 3)[i % 2]
        spec = Spec(get_model(model), c, "wls")
        if not uncertainty._projectable(spec):
            continue
        served.add(c)
        layout, d = spec.layout, data[c]
        x = jnp.asarray(layout.lower + rng.uniform(0.1, 0.9, layout.size) * (layout.upper - layout.lower))

        def both(z):
            full = jax.jacfwd(lambda z: residuals(spec, z, d))(z)
            return uncertainty._projected_normal(spec, z, d), (predict(spec, z, d), full.T @ full)

        (f, jtj), (f_want, want) = jax.jit(both)(x)
        np.testing.assert_allclose(jtj, want, rtol=1e-9, atol=1e-12 * float(jnp.abs(want).max()), err_msg=model)
        np.testing.assert_allclose(f, f_want, rtol=1e-12, atol=1e-14, err_msg=model)
    assert served == {1, 3}


def test_normal_equations_of_a_few_rows_are_their_products():
    """Up to lm.SUMS rows are summed as products (fused), more as a matrix product: the same numbers either way."""
    from brdffit.fitting.lm import SUMS, normal_equations

    rows = jnp.asarray(np.random.default_rng(3).normal(size=(SUMS + 2, 3000)))
    for q in range(1, SUMS + 3):
        want = np.asarray(rows[:q]) @ np.asarray(rows[:q]).T
        got = np.asarray(jax.jit(normal_equations)(rows[:q]))
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9)
        np.testing.assert_array_equal(got, got.T)


def test_a_model_of_the_users_keeps_the_plain_jacobian():
    """A model brdffit does not ship may mix its channels: no compression is assumed for it."""
    from brdffit.fitting.problem import Spec, jacobian_groups
    from brdffit.models import Model, Param

    m = Model("mixes_channels", (Param("kd", 0.0, 1.0, 0.5, per_channel=True),),
              lambda p, g: jnp.mean(p["kd"], axis=-1, keepdims=True) * g.ci)
    assert jacobian_groups(Spec(m, 3, "wls")) is None


def test_a_solve_at_its_optimum_stops_there():
    """A solve whose last accepted step lowered the cost by a hair more than ftol went on rejecting steps that
    could not lower a cost already at its rounding: cook_torrance from roughness 0.2 took 9 to 14 steps (by
    the rounding of its sums) where 5 reach the optimum to the last digit (each a full pass over the data).  The Gauss-Newton decrement (the
    undamped model's promise below ftol of the cost) ends it there."""
    from brdffit.fitting import solvers
    from brdffit.fitting.problem import Spec, prepare_data
    from brdffit.models import get_model

    truth = {"kd": [0.5, 0.2, 0.1], "f0": [0.04, 0.05, 0.06], "roughness": 0.3}
    s, _ = synth.generate("cook_torrance", truth, "hemisphere", seed=0, noise=synth.Instrument(gain=0.01), n=10000)
    spec = Spec(get_model("cook_torrance"), 3, "wls")
    d = {k: jnp.asarray(v) for k, v in prepare_data(s, "wls").items()}
    solve = solvers.solve_fn(spec, "varpro", 200, continuation=False)
    steps, costs = [], []
    for r0 in (0.2, 0.25, 0.32, 0.4, 0.6, 0.9):
        sol = solve(np.array([[0.5, 0.2, 0.1, 0.04, 0.05, 0.06, r0]]), d)
        assert RESULTS(int(sol.result[0])).converged
        steps.append(int(sol.steps[0]))
        costs.append(float(sol.cost[0]))
    np.testing.assert_allclose(costs, min(costs), rtol=1e-10)  # the same optimum from every start
    assert steps[0] <= 6 and sum(steps) <= 32, steps  # before: 9 from 0.2, 41 in all


def test_a_parameter_the_data_do_not_depend_on_does_not_end_the_solve():
    """The Gauss-Newton decrement over every free column was 0 when one column was all zeros (the undamped
    system singular, its step not finite, zeroed): the solve stopped after its first step and called that
    converged (measured on beckmann_conductor, k[0] of a red channel the data did not determine: 1761 against
    the truth's 1746).  The decrement is taken over the columns the data determine."""
    fun = lambda x: jnp.stack([jnp.exp(x[0]) - 20.0, 0.3 * (x[0] - 2.0), 0.0 * x[1]])  # noqa: E731
    sol = jax.jit(lambda x0: levenberg_marquardt(fun, x0, jnp.array([-5.0, -1.0]), jnp.array([5.0, 1.0])))(
        jnp.array([0.0, 0.5]))
    best = jax.jit(lambda x0: levenberg_marquardt(lambda z: fun(jnp.stack([z[0], 0.5])), x0, -jnp.full(1, 5.0),
                                                  jnp.full(1, 5.0)))(jnp.array([0.0]))
    assert RESULTS(int(sol.result)).converged
    np.testing.assert_allclose(float(sol.x[0]), float(best.x[0]), rtol=1e-8)
    np.testing.assert_allclose(float(sol.cost), float(best.cost), rtol=1e-10)
