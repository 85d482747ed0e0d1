"""Values that used to give silently wrong robustness: NaN or infinite parameters, signals and
predicate values, half-precision signals, and signals too short for the formula."""

from __future__ import annotations

import math

import casadi
import numpy as np
import pytest
import torch
from stl_reference import path_start_sums, random_formula

from stlsynth.errors import SignalError, SpecError
from stlsynth.stl import (
    Always,
    And,
    Box,
    Circle,
    Eventually,
    Exact,
    FunctionPredicate,
    Halfspace,
    Not,
    Smooth,
    Until,
    comparison,
    parse,
    robustness,
    robustness_trace,
    satisfied,
    to_casadi,
    to_casadi_trace,
)
from stlsynth.stl.casadi import robustness_tree

P = comparison(0, ">", 0.0)
Q = comparison(1, "<", 1.0)
SEMANTICS = [Exact(), Smooth(5.0)]


def zeros(steps: int, width: int = 2, dtype=torch.float64) -> torch.Tensor:
    return torch.zeros(1, steps, width, dtype=dtype)


# ------------------------------------------------------------------ predicate parameters


@pytest.mark.parametrize(
    ("build", "match"),
    [
        (lambda: Circle(torch.tensor([math.nan, 0.0]), 1.0), r"Circle\.center"),
        (lambda: Circle(torch.zeros(2), torch.tensor(math.inf)), r"Circle\.radius"),
        (lambda: Circle(torch.zeros(2), torch.tensor(-1.0)), r"Circle\.radius must be >= 0"),
        (lambda: Box(torch.tensor([0.0, math.nan]), torch.ones(2)), r"Box\.lower"),
        (lambda: Box(torch.ones(2), torch.zeros(2)), r"Box\.lower .* exceeds Box\.upper"),
        (lambda: Halfspace((0,), torch.tensor([math.inf]), 0.0), r"Halfspace\.normal"),
        (lambda: Circle(torch.zeros(2, dtype=torch.complex64), 1.0), r"Circle\.center"),
        (lambda: Circle(np.array([1 + 1j, 0.0]), 1.0), r"Circle\.center must be real"),
        (lambda: Box((0.0, 0.0), (1.0, 1.0), dims=("a", 1)), r"Box\.dims"),
    ],
)
def test_torch_parameters_are_checked_like_numpy_ones_when_built(build, match):
    with pytest.raises(SpecError, match=match):
        build()


def test_parameter_errors_stay_on_one_line_for_large_batches():
    radius = -np.ones(256)
    with pytest.raises(SpecError) as info:
        Circle(np.zeros((256, 2)), radius)
    assert str(info.value) == "Circle.radius must be >= 0, got an array of shape (256,)"
    with pytest.raises(SpecError) as info:
        Circle(torch.full((300, 2), math.nan), 1.0)
    assert "\n" not in str(info.value) and "tensor of shape (300, 2)" in str(info.value)


def test_nan_centre_set_after_building_is_refused_not_read_as_unsatisfied():
    center = torch.zeros(2)
    obs = Circle(center, 1.0)
    center[0] = math.nan  # in place, after the predicate was built
    for phi in (Eventually(obs), Always(Not(obs))):
        for sem in SEMANTICS:
            with pytest.raises(SignalError, match=r"Circle\.center has the non-finite value nan"):
                robustness(phi, zeros(3, dtype=torch.float32), sem)


def test_negative_radius_and_crossed_box_set_after_building_are_refused():
    radius = torch.tensor(1.0)
    obs = Circle(torch.zeros(2), radius)
    radius -= 2.0
    with pytest.raises(SignalError, match=r"Circle\.radius has a negative entry"):
        robustness(Always(Not(obs)), zeros(3))
    lower = torch.zeros(2)
    box = Box(lower, torch.ones(2))
    lower += 5.0
    with pytest.raises(SignalError, match=r"Box\.lower exceeds Box\.upper"):
        robustness(Eventually(box), zeros(3))


def test_parameter_that_overflows_the_signal_dtype_is_refused_naming_it():
    obs = Circle(np.array([1e150, 0.0]), 1.0)
    assert robustness(Always(Not(obs)), zeros(2)).item() == pytest.approx(1e150)
    with pytest.raises(SignalError, match=r"Circle\.center has the non-finite value inf .*float32"):
        robustness(Always(Not(obs)), zeros(2, dtype=torch.float32))


def test_casadi_numeric_parameters_must_be_finite():
    obs = Circle(casadi.DM([math.nan, 0.0]), 1.0)
    with pytest.raises(SignalError, match=r"Circle\.center has a non-finite value"):
        to_casadi(Always(Not(obs)), np.zeros((3, 2)))


# ---------------------------------------------------------------------- predicate values


def nan_where_seven(signal: torch.Tensor) -> torch.Tensor:
    """1 everywhere but NaN where ``x[0] == 7`` (the issue's ``f``)."""
    ones = torch.ones(signal.shape[:2], dtype=signal.dtype)
    return torch.where(signal[..., 0] == 7.0, math.nan, ones)


def seven_at_step_2(steps: int = 5) -> torch.Tensor:
    signal = zeros(steps)
    signal[0, 2, 0] = 7.0
    return signal


@pytest.mark.parametrize("sem", SEMANTICS, ids=["exact", "smooth"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_function_predicate_value_is_refused_in_both_semantics(sem, bad):
    def fn(signal):
        return torch.where(signal[..., 0] == 7.0, bad, torch.ones(signal.shape[:2]).double())

    f = FunctionPredicate(fn, name="f")
    with pytest.raises(SignalError, match=rf"predicate f has the non-finite value {bad} at "):
        robustness(Always(f, (0, 3)), seven_at_step_2(), sem)
    with pytest.raises(SignalError, match=r"signal 0, step 2; predicate values must be finite"):
        robustness_trace(Always(f, (1, 3)), seven_at_step_2(), sem)


def test_nan_from_a_function_predicate_no_longer_vanishes_in_smooth_semantics():
    # The issue: exact gave NaN and smooth +0.945 for G[0,3] f; now both refuse.
    f = FunctionPredicate(nan_where_seven, name="f")
    for sem in SEMANTICS:
        with pytest.raises(SignalError, match=r"predicate f .* at signal 0, step 2"):
            robustness(Always(f, (0, 3)), seven_at_step_2(), sem)
    # A step that is never read does not matter: F[0,1] f reads steps 0 and 1 only.
    for sem in SEMANTICS:
        assert robustness(Eventually(f, (0, 1)), seven_at_step_2(), sem).item() >= 1.0


def test_non_finite_predicate_value_from_casadi_fn_is_refused():
    f = FunctionPredicate(
        nan_where_seven, name="f", casadi_fn=lambda traj: casadi.DM([1.0, 1.0, math.nan, 1.0])
    )
    with pytest.raises(SignalError, match=r"predicate f has the non-finite value nan at step 2"):
        to_casadi(Always(f, (0, 3)), np.zeros((4, 2)))


def test_large_finite_predicate_values_are_not_mistaken_for_non_finite_ones():
    # Every value is 1e308; their total overflows, which must not be taken for an infinity.
    far = comparison(0, "<", 1e308)
    assert robustness(Always(far), zeros(4)).item() == 1e308
    # The same for parameters: the normal's entries add up to inf.
    wide = Halfspace((0, 1), (1e308, 1e308), -1.0)
    assert robustness(Eventually(wide), zeros(4)).item() == 1.0


def test_function_predicate_must_return_floating_point_values():
    f = FunctionPredicate(lambda s: s[..., 0] > 0, name="f")
    with pytest.raises(SignalError, match=r"predicate f returned a tensor of dtype torch\.bool"):
        robustness(Not(f), zeros(3))


def test_builtin_predicate_value_that_overflows_is_refused():
    huge = Halfspace((0, 1), (1e300, 1e300), 0.0, name="huge")
    signal = torch.full((1, 3, 2), 1e10, dtype=torch.float64)
    with pytest.raises(SignalError, match="predicate huge has the non-finite value inf"):
        robustness(Eventually(huge), signal)


# ------------------------------------------------------------------------------ signals


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32, torch.float16])
def test_non_finite_signal_values_are_refused(bad, dtype):
    signal = zeros(4, dtype=dtype)
    signal[0, 3, 1] = bad
    with pytest.raises(SignalError, match=rf"non-finite value {bad} at index \(0, 3, 1\)"):
        robustness(Eventually(Q), signal)
    with pytest.raises(SignalError, match="non-finite"):
        to_casadi(Eventually(Q), signal[0].double().numpy())
    with pytest.raises(SignalError, match="non-finite"):
        to_casadi(Eventually(Q), casadi.DM(signal[0].double().numpy()))


def test_complex_signals_are_refused_not_cut_to_their_real_part():
    signal = np.zeros((1, 3, 1), dtype=complex)
    signal[0, 1, 0] = 1j
    with pytest.raises(SignalError, match="complex"):
        robustness(P, signal)
    with pytest.raises(SignalError, match="complex"):
        to_casadi(P, signal[0])
    with pytest.raises(SignalError, match="floating-point"):
        robustness(P, torch.from_numpy(signal))


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_signals_are_evaluated_in_float32(dtype):
    x = torch.tensor([[[1000.0]]], dtype=dtype)  # exact in both formats
    # In half precision 999.9 rounds to 1000 and the margin vanishes; in float32 it is
    # 1000 - 999.9000244 = 0.0999756.
    above = comparison(0, ">", 999.9)
    rho = robustness(above, x)
    assert rho.dtype == torch.float32
    assert rho.item() == pytest.approx(0.1, abs=1e-4) and bool(satisfied(above, x))
    # 70000 overflows float16 (largest finite value 65504).
    assert robustness(comparison(0, "<", 70000.0), x).item() == 69000.0
    smooth = robustness(Eventually(comparison(0, "<", 70000.0)), x, Smooth(2.0))
    assert smooth.dtype == torch.float32 and smooth.item() == pytest.approx(69000.0)


def test_half_precision_signal_gets_gradients():
    x = torch.tensor([[[1.0], [3.0], [2.0]]], dtype=torch.float16, requires_grad=True)
    robustness(Eventually(P), x).sum().backward()
    assert x.grad.dtype == torch.float16 and x.grad[0, :, 0].tolist() == [0.0, 1.0, 0.0]


# ------------------------------------------------------------------------- short signals


EVALUATIONS = {
    "robustness": lambda phi, s: robustness(phi, s),
    "smooth": lambda phi, s: robustness(phi, s, Smooth(3.0)),
    "trace": lambda phi, s: robustness_trace(phi, s),
    "satisfied": lambda phi, s: satisfied(phi, s),
    "to_casadi": lambda phi, s: to_casadi(phi, s[0].numpy()),
    "to_casadi_trace": lambda phi, s: to_casadi_trace(phi, casadi.SX.sym("X", s.shape[1], 2)),
    "robustness_tree": lambda phi, s: robustness_tree(phi, casadi.SX.sym("X", s.shape[1], 2)),
}


@pytest.mark.parametrize("how", sorted(EVALUATIONS))
def test_signal_shorter_than_the_formula_needs_is_a_signal_error(how):
    # The issue: G[10,20] on T = 5 gave +inf, "satisfied".
    with pytest.raises(
        SignalError,
        match=r"signal has 6 steps \(T = 5\) but the formula needs at least 11: its operators' "
        r"windows start up to 10 steps after step 0 \(its horizon is 20 steps\)",
    ):
        EVALUATIONS[how](Always(P, (10, 20)), zeros(6))


@pytest.mark.parametrize(
    "phi",
    [
        And(P, Always(Q, (10, 20))),  # used to drop the G conjunct silently: min(p, +inf)
        Eventually(Always(Q, (10, 20)), (0, 2)),
        Until(P, Q, (6, 8)),
        Until(Always(P, (6, None)), Q, (0, 2)),  # the left operand is needed from step 0
        Not(Eventually(P, (3, 3)) & Eventually(Q, (6, 6))),
    ],
    ids=str,
)
def test_any_window_empty_at_its_first_step_is_refused(phi):
    assert phi.min_horizon > 5
    with pytest.raises(SignalError, match=r"T = 5\)"):
        robustness(phi, zeros(6))


def test_windows_partly_past_the_end_are_cut_as_documented():
    x = torch.tensor([[[0.1], [-0.3], [0.5], [0.2], [-0.1], [0.4]]], dtype=torch.float64)
    # G[3,20] at T = 5 looks at steps 3..5: min(0.2, -0.1, 0.4).
    assert robustness(Always(P, (3, 20)), x).item() == pytest.approx(-0.1)
    assert robustness(Always(P, (5, 20)), x).item() == pytest.approx(0.4)  # T = min_horizon
    # Later steps of a trace keep the empty-window values.
    assert robustness_trace(Always(P, (5, 20)), x)[0].tolist() == [0.4] + [math.inf] * 5
    # An inner window past the end at a later step: G[2,2] p at steps 2 and 3 (T = 3) is
    # +inf, so F[0,3] G[2,2] p is +inf.
    assert robustness(Eventually(Always(P, (2, 2)), (0, 3)), x[:, :4]).item() == math.inf


def test_min_horizon_is_the_largest_sum_of_starts_along_a_path_and_the_exact_threshold():
    rng = np.random.default_rng(17)
    for _ in range(200):
        phi = random_formula(rng, int(rng.integers(1, 5)), 2, 30)
        need = phi.min_horizon
        assert need == max(path_start_sums(phi)), str(phi)
        signal = torch.from_numpy(rng.normal(size=(1, need + 1, 2)))
        robustness(phi, signal)  # T = min_horizon is enough
        if need > 0:
            with pytest.raises(SignalError, match=f"needs at least {need + 1}"):
                robustness(phi, signal[:, :need])


def test_parsed_specification_on_a_long_enough_signal_is_unchanged():
    phi = parse("G[0,10] (x[0] > 1 -> F[2,3] x[1] < 2)")
    assert (phi.min_horizon, phi.horizon) == (2, 13)
    x = torch.zeros(1, 14, 2, dtype=torch.float64)
    x[0, :, 0] = 2.0  # x[0] > 1 always; x[1] = 0 < 2 always: robustness min(-1 v 2) = 2
    assert robustness(phi, x).item() == pytest.approx(2.0)
