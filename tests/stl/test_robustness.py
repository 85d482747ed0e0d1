"""The vectorised robustness against the naive transcription of the definitions, hand
computations, the log-sum-exp bound, and gradcheck."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from stl_reference import (
    naive_robustness,
    random_formula,
    smooth_error_bound,
    smooth_max_fn,
)

from stlsynth.errors import ConfigError, SignalError, SpecError
from stlsynth.stl import (
    Always,
    Box,
    Circle,
    Eventually,
    Exact,
    FunctionPredicate,
    Interval,
    Smooth,
    Until,
    comparison,
    parse,
    robustness,
    robustness_trace,
    satisfied,
)

N_FORMULAS = 500


def _random_cases(seed: int, count: int, horizon: int = 9, n: int = 3):
    rng = np.random.default_rng(seed)
    for _ in range(count):
        phi = random_formula(rng, int(rng.integers(1, 5)), n, horizon)
        signal = rng.normal(size=(2, horizon + 1, n))
        yield phi, signal


def test_naive_reference_agrees_on_500_random_formulas_exact():
    ops_seen = set()
    for phi, signal in _random_cases(0, N_FORMULAS):
        ops_seen |= {type(node).__name__ for node in phi.walk()}
        got = robustness_trace(phi, torch.from_numpy(signal)).numpy()
        want = np.array(
            [[naive_robustness(phi, s, t) for t in range(signal.shape[1])] for s in signal]
        )
        np.testing.assert_allclose(got, want, atol=1e-9, rtol=0, err_msg=str(phi))
    assert ops_seen >= {
        "Not", "And", "Or", "Implies", "Eventually", "Always", "Until", "Halfspace", "Box", "Circle"
    }  # fmt: skip


@pytest.mark.parametrize("k", [0.5, 5.0, 40.0])
def test_naive_reference_agrees_on_random_formulas_smooth(k):
    for phi, signal in _random_cases(1, N_FORMULAS // 2):
        got = robustness_trace(phi, torch.from_numpy(signal), Smooth(k)).numpy()
        want = np.array(
            [
                [naive_robustness(phi, s, t, smooth_max_fn(k)) for t in range(signal.shape[1])]
                for s in signal
            ]
        )
        np.testing.assert_allclose(got, want, atol=1e-9, rtol=1e-12, err_msg=str(phi))


def test_hand_computed_values():
    x = torch.tensor([[[0.1], [-0.3], [0.5], [0.2], [-0.1]]], dtype=torch.float64)
    p = comparison(0, ">", 0.0)
    q = comparison(0, "<", 0.0)
    assert robustness(Eventually(p, (1, 2)), x).item() == pytest.approx(0.5)
    assert robustness(Always(p, (0, 2)), x).item() == pytest.approx(-0.3)
    # Windows are cut at the last step: F[3,8] at t=0 looks at steps 3..4.
    trace = robustness_trace(Eventually(p, (3, 8)), x)[0].tolist()
    assert trace == pytest.approx([0.2, -0.1, -math.inf, -math.inf, -math.inf])
    trace = robustness_trace(Always(p, (3, 8)), x)[0].tolist()
    assert trace == pytest.approx([-0.1, -0.1, math.inf, math.inf, math.inf])
    # p U[0,2] q at t=0 by the paper's definition (t1 included in the left window):
    # t1=0: min(q0=-0.1, p0=0.1) = -0.1; t1=1: min(q1=0.3, p0, p1=-0.3) = -0.3;
    # t1=2: min(q2=-0.5, ...) = -0.5  ->  max = -0.1.  RTAMT (t1 excluded) gives 0.1.
    assert robustness(Until(p, q, (0, 2)), x).item() == pytest.approx(-0.1)


def test_paper_specification_on_a_hand_trajectory():
    goal = Box((6.0, 14.0), (10.0, 16.0))
    t1, t2 = Box((0.0, 7.0), (3.0, 10.0)), Box((13.0, 7.0), (16.0, 10.0))
    obs = Circle((8.0, 11.0), 1.5)
    phi = parse(
        "(F[0,3] t1 | F[0,3] t2) & F[0,3] goal & G[0,3] !obs",
        predicates={"goal": goal, "t1": t1, "t2": t2, "obs": obs},
    )
    path = torch.tensor([[[2.0, 2.0], [1.0, 8.0], [5.0, 12.0], [7.0, 15.0]]], dtype=torch.float64)
    # transit 1 at step 1: margins (1, 2, 1, 2) -> 1; goal at step 3: margins (1, 3, 1, 1) -> 1;
    # obstacle: nearest point (5, 12) at distance sqrt(10) - 1.5 = 1.6623.
    assert robustness(phi, path).item() == pytest.approx(1.0)
    moved = Circle((6.0, 12.5), 1.5)
    phi2 = parse("F[0,3] goal & G[0,3] !obs", predicates={"goal": goal, "obs": moved})
    expected = math.hypot(1.0, 0.5) - 1.5
    assert robustness(phi2, path).item() == pytest.approx(expected)
    assert not bool(satisfied(phi2, path)[0])


def test_batched_parameters_differ_per_instance():
    centers = torch.tensor([[0.0, 0.0], [10.0, 0.0]], dtype=torch.float64)
    phi = Always(Circle(centers, torch.tensor([1.0, 2.0], dtype=torch.float64), inside=False))
    signal = torch.zeros(2, 3, 2, dtype=torch.float64)
    assert robustness(phi, signal).tolist() == pytest.approx([-1.0, 8.0])
    with pytest.raises(SignalError, match=r"Circle\.center"):
        robustness(phi, torch.zeros(3, 3, 2))


@pytest.mark.parametrize("k", [1.0, 4.0, 16.0, 64.0, 256.0])
def test_smooth_tends_to_exact_within_the_log_sum_exp_bound(k):
    horizon = 9
    for phi, signal in _random_cases(2, 100, horizon):
        s = torch.from_numpy(signal)
        exact = robustness_trace(phi, s)
        smooth = robustness_trace(phi, s, Smooth(k))
        finite = torch.isfinite(exact)
        assert torch.equal(finite, torch.isfinite(smooth))
        assert torch.equal(exact[~finite], smooth[~finite])
        err = (smooth - exact)[finite].abs().max().item() if finite.any() else 0.0
        assert err <= smooth_error_bound(phi, horizon, k) + 1e-9, str(phi)


def test_smooth_max_is_an_over_estimate_of_max():
    p = comparison(0, ">", 0.0)
    s = torch.randn(50, 12, 1, dtype=torch.float64)
    for k in (1.0, 10.0):
        exact = robustness(Eventually(p), s)
        smooth = robustness(Eventually(p), s, Smooth(k))
        assert torch.all(smooth >= exact)
        assert torch.all(smooth <= exact + math.log(12) / k + 1e-12)


def test_gradcheck_smooth_float64():
    rng = np.random.default_rng(3)
    checked = 0
    for phi, signal in _random_cases(4, 60, horizon=5, n=2):
        s = torch.from_numpy(signal).requires_grad_(True)
        value = robustness(phi, s, Smooth(3.0))
        if not torch.isfinite(value).all():
            continue
        assert torch.autograd.gradcheck(
            lambda z, phi=phi: robustness(phi, z, Smooth(3.0)), (s,), eps=1e-6, atol=1e-5
        ), str(phi)
        checked += 1
    assert checked >= 30
    # Gradients with respect to predicate parameters (obstacle centres) too.
    center = torch.tensor(rng.normal(size=(2, 2)), requires_grad=True)
    signal = torch.tensor(rng.normal(size=(2, 6, 2)))
    phi = Always(Circle(center, 0.5, inside=False), (0, 5))
    assert torch.autograd.gradcheck(
        lambda c: robustness(Always(Circle(c, 0.5, inside=False)), signal, Smooth(2.0)),
        (center,),
    )
    assert robustness(phi, signal).shape == (2,)


def test_exact_gradient_flows_to_the_arg_max():
    p = comparison(0, ">", 0.0)
    s = torch.tensor([[[0.0], [3.0], [1.0]]], requires_grad=True)
    robustness(Eventually(p), s).sum().backward()
    assert s.grad[0, :, 0].tolist() == [0.0, 1.0, 0.0]


def test_float32_and_float64_agree_and_keep_dtype():
    for phi, signal in _random_cases(5, 40):
        s64 = torch.from_numpy(signal)
        r64 = robustness(phi, s64, Smooth(5.0))
        r32 = robustness(phi, s64.float(), Smooth(5.0))
        assert r32.dtype == torch.float32 and r64.dtype == torch.float64
        finite = torch.isfinite(r64)
        torch.testing.assert_close(r32[finite].double(), r64[finite], atol=1e-4, rtol=1e-4)


def test_smooth_does_not_hit_float32_denormals_slowly():
    # Values far apart make exp() arguments below -87 in float32; they are clamped.
    p = comparison(0, ">", 0.0)
    s = torch.linspace(-1e4, 1e4, 26).reshape(1, 26, 1).repeat(8, 1, 1).float()
    r = robustness(Eventually(p), s.requires_grad_(True), Smooth(20.0))
    r.sum().backward()
    assert torch.isfinite(s.grad).all()
    assert r[0].item() == pytest.approx(1e4)


def test_function_predicate():
    h = FunctionPredicate(lambda s: s[..., 0] * s[..., 1], name="prod", width=2)
    s = torch.tensor([[[1.0, 2.0], [-1.0, 3.0]]])
    assert robustness(Always(h), s).item() == pytest.approx(-3.0)
    bad = FunctionPredicate(lambda s: s[..., 0:1], name="bad")
    with pytest.raises(SignalError, match="bad"):
        robustness(bad, s)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu():
    for phi, signal in _random_cases(6, 50):
        s = torch.from_numpy(signal)
        for sem in (Exact(), Smooth(5.0)):
            cpu = robustness_trace(phi, s, sem)
            gpu = robustness_trace(phi, s.cuda(), sem)
            assert gpu.device.type == "cuda"
            torch.testing.assert_close(gpu.cpu(), cpu, atol=1e-9, rtol=1e-9)


# ------------------------------------------------------------------------------ bad input


@pytest.mark.parametrize(
    ("signal", "match"),
    [
        (torch.zeros(5, 2), r"shape \(B, T\+1, n\)"),
        (torch.zeros(1, 1, 5, 2), r"shape \(B, T\+1, n\)"),
        (torch.zeros(1, 0, 2), "empty axis"),
        (torch.zeros(1, 4, 2, dtype=torch.int64), "floating-point"),
        (torch.tensor([[[0.0], [float("nan")]]]), r"non-finite value nan at index \(0, 1, 0\)"),
        ("not a signal", "numeric array"),
    ],
)
def test_bad_signals_name_the_problem(signal, match):
    with pytest.raises(SignalError, match=match):
        robustness(comparison(0, ">", 0.0), signal)


def test_too_narrow_signal_names_the_predicate_and_component():
    with pytest.raises(SignalError, match=r"2 components .* x\[4\] > 1.0 reads component 4"):
        robustness(comparison(4, ">", 1.0), torch.zeros(1, 3, 2))


def test_bad_intervals_and_temperatures():
    p = comparison(0, ">", 0.0)
    with pytest.raises(SpecError, match="start > end"):
        Eventually(p, (5, 2))
    with pytest.raises(SpecError, match="start must be >= 0"):
        Always(p, (-1, 2))
    with pytest.raises(SpecError, match="integer"):
        Interval(0.5, 2)
    for k in (0.0, -1.0, float("inf"), float("nan"), "10"):
        with pytest.raises(ConfigError, match="temperature"):
            Smooth(k)
    with pytest.raises(SpecError, match="semantics"):
        robustness(p, torch.zeros(1, 2, 1), semantics="smooth")
    with pytest.raises(SpecError, match="formula"):
        robustness("F x", torch.zeros(1, 2, 1))
    with pytest.raises(SpecError, match=r"Box\.lower"):
        Box((1.0, 1.0), (0.0, 2.0))
