"""The controllers teach the solver (stlsynth.resolve): re-solving leaves every satisfied
row as it was, never lowers a robustness, stores exact values, and a controller that
replays satisfying controls makes the unsatisfied rows satisfied."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from stlsynth.data import OptimalSet
from stlsynth.errors import ConfigError
from stlsynth.models import Controller, RNNController
from stlsynth.options import IpoptOptions
from stlsynth.resolve import ResolveOptions, resolve_unsatisfied
from stlsynth.scenarios import ReachViaTransit
from stlsynth.systems import DoubleIntegrator
from stlsynth.trajopt import evaluate_controls

ROLLOUTS_ONLY = ResolveOptions(ipopt=None)


class Replay(Controller, kind="test_resolve.Replay"):
    """Replays stored controls: each instance is recognised by its ``(x0, params)`` among
    the stored ones, and step ``k`` returns that instance's ``U[k]`` (float64)."""

    def __init__(self, x0, params, U):
        super().__init__()
        self.register_buffer("keys", torch.as_tensor(_keys(x0, params), dtype=torch.float64))
        self.register_buffer("U", torch.as_tensor(U, dtype=torch.float64))

    def initial_state(self, x0, params):
        d = torch.cdist(torch.as_tensor(_keys(x0, params)).to(self.keys), self.keys)
        return (d.argmin(1), torch.zeros(len(x0), dtype=torch.long))

    def step(self, x, params, state):
        row, k = state
        return self.U[row, k], (row, k + 1)

    def architecture(self):
        return {"kind": self.kind}

    @classmethod
    def for_system(cls, system, options, environment):
        raise NotImplementedError


def _keys(x0, params):
    x0 = torch.as_tensor(x0, dtype=torch.float64)
    return torch.cat([x0, torch.as_tensor(params, dtype=torch.float64).flatten(1)], 1)


def optimal_set(scenario, x0, params, U, failed=None):
    """An OptimalSet of controls ``U`` (N, T, n_u), scored exactly; ``failed`` rows get
    the placeholders of a failed solve."""
    n = len(x0)
    failed = np.zeros(n, dtype=bool) if failed is None else np.asarray(failed, dtype=bool)
    U, X, rho, cost, obj = evaluate_controls(scenario, x0, params, U)
    U, X = np.where(failed[:, None, None], 0.0, U), np.where(failed[:, None, None], 0.0, X)
    return OptimalSet(
        index=np.arange(n, dtype=np.int64),
        x0=np.asarray(x0, dtype=np.float64),
        params=np.asarray(params, dtype=np.float64),
        X=X,
        U=U,
        robustness=np.where(failed, -np.inf, rho),
        control_cost=np.where(failed, np.inf, cost),
        objective=np.where(failed, np.inf, obj),
        status=np.array(["error: test" if f else "Solve_Succeeded" for f in failed]),
        failed=failed,
        iterations=np.full(n, 7, dtype=np.int64),
        solve_time=np.full(n, 0.5),
        method=np.array(["batched"] * n),
        start=np.array(["zero"] * n),
    )


@pytest.fixture(scope="module")
def scenario():
    return ReachViaTransit()


@pytest.fixture(scope="module")
def known(scenario):
    """Instances and, for each, a satisfying control sequence: its best heuristic guess
    (the instances where none satisfies are left out)."""
    inst = scenario.instances(0, "solve", range(12))
    keep, good = [], []
    for i in range(len(inst)):
        guesses = np.stack(list(scenario.initial_guesses(inst.x0[i], inst.params[i]).values()))
        n = len(guesses)
        x0, params = np.repeat(inst.x0[i : i + 1], n, 0), np.repeat(inst.params[i : i + 1], n, 0)
        rho = evaluate_controls(scenario, x0, params, guesses)[2]
        if rho.max() > 0.02:
            keep.append(i)
            good.append(guesses[int(np.argmax(rho))])
    assert len(keep) >= 6
    return inst.x0[keep], inst.params[keep], np.stack(good)


def _assert_resolved_properly(scenario, before, resolved):
    after = resolved.optimal
    assert len(after) == len(before)
    for f in dataclasses.fields(OptimalSet):
        old, new = getattr(before, f.name), getattr(after, f.name)
        assert new.dtype.kind == old.dtype.kind and new.shape == old.shape, f.name
        if old.dtype.kind != "U":
            assert new.dtype == old.dtype, f.name
    changed = np.zeros(len(before), dtype=bool)
    changed[resolved.replaced] = True
    assert set(resolved.replaced) <= set(resolved.rows)
    assert not np.any(changed & before.satisfied)
    for f in dataclasses.fields(OptimalSet):  # every row not replaced: bit for bit
        old, new = getattr(before, f.name), getattr(after, f.name)
        np.testing.assert_array_equal(new[~changed], old[~changed], err_msg=f.name)
    assert np.all(after.robustness >= before.robustness)
    assert np.all(after.robustness[changed] > before.robustness[changed])
    assert not after.failed[changed].any()
    if changed.any():
        _, X, rho, cost, obj = evaluate_controls(
            scenario, after.x0[changed], after.params[changed], after.U[changed]
        )
        np.testing.assert_allclose(after.robustness[changed], rho, atol=1e-9, rtol=0)
        np.testing.assert_allclose(after.X[changed], X, atol=1e-9, rtol=0)
        np.testing.assert_allclose(after.objective[changed], obj, atol=1e-9, rtol=0)
        np.testing.assert_allclose(after.control_cost[changed], cost, atol=1e-9, rtol=0)
        assert np.all(after.solve_time[changed] >= before.solve_time[changed])
        assert all(s.startswith("policy:") for s in after.start[changed])
    assert resolved.satisfied_before == pytest.approx(before.satisfied.mean())
    assert resolved.satisfied_after == pytest.approx(after.satisfied.mean())
    assert resolved.satisfied_after >= resolved.satisfied_before
    assert resolved.improved == changed.sum()


@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=st.data())
def test_resolving_keeps_satisfied_rows_and_never_lowers_robustness(scenario, known, data):
    x0, params, good = known
    n = len(x0)
    # Stored: each row good, zero controls, a scaled copy of the good ones, or failed.
    stored_kind = data.draw(st.lists(st.sampled_from("gzsf"), min_size=n, max_size=n))
    played_kind = data.draw(st.lists(st.sampled_from("gzs"), min_size=n, max_size=n))
    scale = data.draw(st.floats(0.0, 1.5))

    def controls(kinds):
        table = {"g": good, "z": np.zeros_like(good), "s": scale * good, "f": good}
        return np.stack([table[k][i] for i, k in enumerate(kinds)])

    before = optimal_set(
        scenario, x0, params, controls(stored_kind), [k == "f" for k in stored_kind]
    )
    controllers = {"replay": Replay(x0, params, controls(played_kind))}
    resolved = resolve_unsatisfied(scenario, before, controllers, ROLLOUTS_ONLY)
    _assert_resolved_properly(scenario, before, resolved)
    np.testing.assert_array_equal(resolved.rows, np.flatnonzero(~before.satisfied))


def test_a_replaying_controller_makes_every_unsatisfied_row_satisfied(scenario, known):
    x0, params, good = known
    n = len(x0)
    stored = good.copy()
    poor = np.arange(n) % 2 == 0
    stored[poor] = 0.0
    before = optimal_set(scenario, x0, params, stored, failed=np.arange(n) == 2)
    assert (~before.satisfied).sum() == poor.sum()
    resolved = resolve_unsatisfied(scenario, before, [Replay(x0, params, good)], ROLLOUTS_ONLY)
    _assert_resolved_properly(scenario, before, resolved)
    assert resolved.optimal.satisfied.all()
    assert resolved.satisfied_before == pytest.approx(1 - poor.mean())
    assert resolved.satisfied_after == 1.0
    assert set(resolved.optimal.start[poor]) == {"policy:0"}
    assert set(resolved.optimal.method[poor]) == {"rollout"}


def test_ipopt_from_the_rollouts_solves_the_unsatisfied_rows(scenario, known):
    x0, params, good = (a[:3] for a in known)
    before = optimal_set(scenario, x0, params, np.zeros_like(good))
    assert not before.satisfied.any()
    options = ResolveOptions(ipopt=IpoptOptions(max_iter=40), rollouts=False, limit=2)
    resolved = resolve_unsatisfied(scenario, before, {"good": Replay(x0, params, good)}, options)
    _assert_resolved_properly(scenario, before, resolved)
    np.testing.assert_array_equal(resolved.rows, [0, 1])
    np.testing.assert_array_equal(resolved.replaced, [0, 1])
    after = resolved.optimal
    assert after.satisfied[:2].all() and not after.satisfied[2]
    assert set(after.method[:2]) == {"ipopt"} and set(after.start[:2]) == {"policy:good"}


def test_only_failed_rows_when_asked(scenario, known):
    x0, params, good = known
    failed = np.arange(len(x0)) < 2
    before = optimal_set(scenario, x0, params, np.zeros_like(good), failed)
    options = ResolveOptions(ipopt=None, rows="failed")
    resolved = resolve_unsatisfied(scenario, before, [Replay(x0, params, good)], options)
    _assert_resolved_properly(scenario, before, resolved)
    np.testing.assert_array_equal(resolved.rows, [0, 1])
    assert resolved.optimal.satisfied[:2].all() and not resolved.optimal.satisfied[2:].any()


def test_nothing_to_resolve_returns_the_set_unchanged(scenario, known):
    x0, params, good = known
    before = optimal_set(scenario, x0, params, good)
    resolved = resolve_unsatisfied(scenario, before, [Replay(x0, params, good)], ROLLOUTS_ONLY)
    assert resolved.optimal is before and resolved.improved == 0 and len(resolved.rows) == 0


def test_bad_controllers_are_refused_by_name(scenario, known):
    x0, params, good = known
    before = optimal_set(scenario, x0, params, np.zeros_like(good))
    with pytest.raises(ValueError, match="at least one controller"):
        resolve_unsatisfied(scenario, before, [], ROLLOUTS_ONLY)
    with pytest.raises(ValueError, match="at least one controller"):
        resolve_unsatisfied(scenario, before, {}, ROLLOUTS_ONLY)
    with pytest.raises(TypeError, match="'bad' is a str"):
        resolve_unsatisfied(scenario, before, {"bad": "single"}, ROLLOUTS_ONLY)
    system = DoubleIntegrator(dim=3)
    other = RNNController(system.n_x, system.n_u, system.u_min, system.u_max, hidden=4)
    n_x = scenario.system.n_x
    wanted = rf"'3d' is for a system of n_x = 6, but the scenario's system has n_x = {n_x}"
    with pytest.raises(ValueError, match=wanted):
        resolve_unsatisfied(scenario, before, {"3d": other}, ROLLOUTS_ONLY)
    wide = Replay(x0, params, np.zeros((len(x0), scenario.horizon, 3)))
    with pytest.raises(ValueError, match="controller 'wide' cannot drive"):
        resolve_unsatisfied(scenario, before, {"wide": wide}, ROLLOUTS_ONLY)


def test_bad_options_are_refused():
    with pytest.raises(ConfigError, match="no candidates"):
        ResolveOptions(ipopt=None, rollouts=False)
    with pytest.raises(ConfigError, match=r"resolve\.limit"):
        ResolveOptions(limit=0)
    with pytest.raises(ConfigError, match=r"resolve\.rows"):
        ResolveOptions(rows="all")
