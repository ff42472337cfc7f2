"""The default fit's search as a state: its stopping rules read off a :class:`~brdffit.fitting.search.SearchState`
with a scripted solver (each start's cost chosen by the test), and one candidate step for a fit and a batch."""

import dataclasses

import numpy as np
import pytest

import brdffit
from brdffit import synth
from brdffit.errors import OptionError
from brdffit.fitting import api, search as S
from brdffit.fitting.problem import Spec, bucket, one_set, prepare_stack
from brdffit.fitting.solution import RESULTS

NOISE = synth.Instrument(gain=0.02, floor=0.002)


@pytest.fixture(scope="module")
def ggx():
    """ggx (two shape parameters: not an exact profile) and a small sample set with sigmas."""
    s, _ = synth.generate("ggx", {"kd": [0.3, 0.2, 0.1], "f0": 0.04, "alpha_x": 0.2, "alpha_y": 0.3}, "hemisphere",
                          seed=2, noise=NOISE, n=200)
    return Spec(brdffit.get_model("ggx"), 3, "wls"), s


def _ranking(spec, n=12):
    """``n`` candidates, best first, each far from the others in the unit box; candidate k has k in its first
    entry (its tag), and every third is a local minimum of the scan."""
    cands = np.repeat(spec.layout.default[None], n, axis=0)
    cands[:, 0] = np.arange(n)
    unit = np.zeros((n, spec.layout.size))
    unit[:, -1] = 2 * S.MIN_DISTANCE * np.arange(n)
    return cands, unit, np.arange(n) % 3 == 0


class Script:
    """A solver whose cost for a start is ``cost(tag)``: a candidate's tag (its first entry), or None for a
    space-filling start; every start ends with ``result`` (converged).  ``starts`` records the tags in order."""

    def __init__(self, cost, result=RESULTS.FTOL):
        self.cost, self.result, self.starts = cost, result, []

    def __call__(self, spec, starts, d, max_steps, method=None):
        tags = [int(x[0]) if float(x[0]).is_integer() else None for x in starts]
        self.starts += tags
        costs = np.array([self.cost(t) for t in tags], float)
        return np.array(starts), costs, np.ones(len(tags), int), np.full(len(tags), int(self.result))


def _state(spec, samples, script, monkeypatch, ranking=None):
    """The state after the first start, candidate 0, solved by ``script`` (which then solves the rest)."""
    monkeypatch.setattr(S, "_solve", script)
    first = _ranking(spec)
    state = S.SearchState(spec, samples, {}, {}, first if ranking is None else ranking, [0])
    state.add(*script(spec, first[0][:1], None, 200))
    return state


def _chi2(spec, samples, per_dof):
    """The cost whose chi-square is ``per_dof`` times its degrees of freedom."""
    per_cost, dof = S._noise(spec, samples)
    return per_dof * dof / per_cost


def test_data_the_first_start_explains_need_no_ranking(ggx, monkeypatch):
    """With sigmas, a first start that explains the data and converged ends the search: no second start, and
    the ranking (a function: the profile's, made on the host only where needed) is never made."""
    spec, s = ggx
    made = []
    script = Script(lambda tag: _chi2(spec, s, 1.0))
    state = _state(spec, s, script, monkeypatch, ranking=lambda: made.append(1) or _ranking(spec))
    out = S.conclude(state)
    assert not made and script.starts == [0] and len(out.costs) == 1 and out.found_by == 1
    assert not out.escalated and not state.second_won and state.tried == [0] and state.restarts == 0
    assert out.result == int(RESULTS.FTOL) and state.explained() and state.settled()


def test_without_sigmas_the_second_basin_gets_a_start(ggx, monkeypatch):
    """Without sigmas nothing tells a false minimum: the best competitive other local minimum (candidate 3)
    gets a start; it did not win, so the search ends."""
    spec, s = ggx
    script = Script(lambda tag: {0: 1.0, 3: 2.0}[tag])
    state = _state(spec, dataclasses.replace(s, sigma=None), script, monkeypatch)
    out = S.conclude(state)
    assert script.starts == [0, 3] and state.tried == [0, 3] and not state.second_won
    assert out.costs == (1.0, 2.0) and not out.escalated and out.cost == 1.0


def test_a_second_basin_that_wins_escalates_until_its_cost_is_found_twice(ggx, monkeypatch):
    """The second basin won: the further candidates run in the ranking's order, skipping the tried ones, until
    a second start reaches the best cost (candidate 2 here), with no space-filling start."""
    spec, s = ggx
    script = Script(lambda tag: {0: 2.0, 3: 1.0, 1: 1.5, 2: 1.0}.get(tag, 3.0))
    state = _state(spec, dataclasses.replace(s, sigma=None), script, monkeypatch)
    out = S.conclude(state)
    assert state.second_won and out.escalated
    assert script.starts == [0, 3, 1, 2] and out.found_by == 2 and out.cost == 1.0


def test_unexplained_data_end_after_patience_space_filling_starts(ggx, monkeypatch):
    """Data that no start explains (a model that cannot fit them): the second basin, MORE further candidates,
    then space-filling starts until PATIENCE in a row found nothing lower."""
    spec, s = ggx
    script = Script(lambda tag: _chi2(spec, s, 100.0 if tag == 0 else 200.0 if tag is not None else 300.0))
    state = _state(spec, s, script, monkeypatch)
    out = S.conclude(state)
    assert script.starts[:2] == [0, 3] and script.starts[2:2 + S.MORE] == [1, 2, 4, 5, 6, 7]
    assert script.starts[2 + S.MORE:] == [None] * S.PATIENCE
    assert out.escalated and out.cost == _chi2(spec, s, 100.0) and not state.explained() and state.settled()


def test_nothing_finite_tries_every_start(ggx, monkeypatch):
    """No start gives a finite cost: every further candidate and every space-filling start is solved, and the
    outcome says not finite."""
    spec, s = ggx
    script = Script(lambda tag: np.inf, result=RESULTS.NONFINITE)
    out = S.conclude(_state(spec, s, script, monkeypatch))
    assert len(script.starts) == 1 + S.MORE + S.FILL and out.escalated
    assert out.result == int(RESULTS.NONFINITE) and out.found_by == 0 and all(c == np.inf for c in out.costs)


def test_the_restarts_run_while_they_lower_the_cost(ggx, monkeypatch):
    """A model's restart map (a conductor's other conductors) is solved while it lowers the best cost, at most
    RESTARTS times, each from the best solution so far."""
    spec, s = ggx
    froms = []

    def restart(spec, d_host, x):
        froms.append(int(x[0]))
        out = x.copy()
        out[0] = 100 + len(froms)
        return out

    monkeypatch.setattr(S, "restart", restart)
    script = Script(lambda tag: 1.0 if tag == 0 else 1.0 / (tag - 99))
    state = _state(spec, s, script, monkeypatch)
    S._restarts(state)
    assert state.restarts == S.RESTARTS and froms == [0, 101, 102] and script.starts == [0, 101, 102, 103]
    assert state.best.x[0] == 103 and state.cost == 0.25


def test_one_rule_for_auto_and_one_check_of_the_options():
    """``auto`` is decided by one function, the one every module uses; the options by one check."""
    from brdffit import fitting, folder

    spec = Spec(brdffit.get_model("ggx_conductor"), 3, "wls")
    assert fitting.method_for is api.method_for is S.method_for
    assert S.method_for(spec, None) == S.method_for(spec, "auto") == "lm"
    assert S.method_for(Spec(brdffit.get_model("ggx"), 3, "wls"), None) == "varpro"
    with pytest.raises(OptionError, match="starts"):
        folder.check_options(folder.Options(("ggx",), fit={"starts": 0}))


@pytest.mark.parametrize("model", ["ggx", "ggx_conductor"])
def test_a_fit_and_a_batch_share_the_candidate_step(model):
    """:func:`~.search.candidates` of one set and of a chunk of two (the other problem's outcomes given: a
    conductor's surrogate): the same ranking per set, from one scan of the chunk."""
    spec = Spec(brdffit.get_model(model), 3, "wls")
    truth = {"kd": [0.3, 0.2, 0.1], "f0": 0.04, "alpha_x": 0.2, "alpha_y": 0.3} if model == "ggx" else \
        {"kd": 0.0, "eta": [0.2, 0.9, 1.1], "k": [3.9, 2.4, 2.2], "alpha_x": 0.15, "alpha_y": 0.25}
    sets = [synth.generate(model, truth, "hemisphere", seed=k, noise=NOISE, n=300)[0] for k in range(2)]
    stacked = prepare_stack(sets, "wls", bucket(300))
    datas = [one_set(stacked, i) for i in range(2)]
    others = []

    def single(i):
        def searched(other):
            others.append(S.search(other, sets[i], datas[i], datas[i]))
            return others[-1:]
        (ranked,) = S.candidates(spec, datas[i], 0, searched)
        return ranked

    singles = [single(i) for i in range(2)]
    chunk = S.candidates(spec, stacked, 0, lambda other: others, np.ones(2, bool))
    assert len(chunk) == 2 and len(others) == (2 if model == "ggx_conductor" else 0)
    for (c1, u1, m1), (c2, u2, m2) in zip(singles, chunk):
        np.testing.assert_allclose(c1, c2, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(u1, u2, rtol=1e-9, atol=1e-12)
        assert np.array_equal(m1, m2)
