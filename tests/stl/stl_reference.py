"""A naive STL evaluator, a direct transcription of the paper's definitions (section II), and
random formula generators (numpy and hypothesis). Used only by the tests, as the reference
the vectorised code must match.
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import strategies as st

from stlsynth.stl import (
    Always,
    And,
    Box,
    Circle,
    Eventually,
    Formula,
    Halfspace,
    Implies,
    Not,
    Or,
    Until,
    comparison,
)


def exact_max(values):
    return max(values) if values else -math.inf


def exact_min(values):
    return min(values) if values else math.inf


def smooth_max_fn(k):
    def smax(values):
        finite = [v for v in values if v != -math.inf]
        if any(v == math.inf for v in finite):
            return math.inf
        if not finite:
            return -math.inf
        m = max(finite)
        return m + math.log(sum(math.exp(k * (v - m)) for v in finite)) / k

    return smax


def min_from_max(maxfn):
    return lambda values: -maxfn([-v for v in values])


def naive_robustness(phi: Formula, x: np.ndarray, t: int, maxfn=exact_max) -> float:
    """rho^phi(x_{t:T}) by the definitions, for one signal ``x`` of shape (T+1, n)."""
    minfn = min_from_max(maxfn)
    last = x.shape[0] - 1
    memo: dict = {}

    def rho(node, s):
        key = (id(node), s)
        if key not in memo:
            memo[key] = _rho(node, s)
        return memo[key]

    def window(interval, s):
        end = last if interval.end is None else min(s + interval.end, last)
        return range(s + interval.start, end + 1)

    def _rho(node, s):
        if isinstance(node, Halfspace):
            normal = np.broadcast_to(np.asarray(node.normal, dtype=float), (len(node.dims),))
            return float(sum(w * x[s, d] for w, d in zip(normal, node.dims)) - node.offset)
        if isinstance(node, Box):
            margins = []
            for i, d in enumerate(node.dims):
                margins += [x[s, d] - node.lower[i], node.upper[i] - x[s, d]]
            return minfn([float(m) for m in margins])
        if isinstance(node, Circle):
            p = np.array([x[s, d] for d in node.dims])
            dist = math.sqrt(float(np.sum((p - node.center) ** 2)))
            return float(node.radius - dist) if node.inside else float(dist - node.radius)
        if isinstance(node, Not):
            return -rho(node.arg, s)
        if isinstance(node, And):
            return minfn([rho(a, s) for a in node.args])
        if isinstance(node, Or):
            return maxfn([rho(a, s) for a in node.args])
        if isinstance(node, Implies):
            return maxfn([-rho(node.left, s), rho(node.right, s)])
        if isinstance(node, Eventually):
            return maxfn([rho(node.arg, s1) for s1 in window(node.interval, s)])
        if isinstance(node, Always):
            return minfn([rho(node.arg, s1) for s1 in window(node.interval, s)])
        if isinstance(node, Until):
            vals = []
            for t1 in window(node.interval, s):
                # t2 ranges over [s, t1], t1 included, as the paper writes.
                vals.append(
                    minfn([rho(node.right, t1)] + [rho(node.left, t2) for t2 in range(s, t1 + 1)])
                )
            return maxfn(vals)
        raise TypeError(type(node))

    return rho(phi, t)


def naive_interval(phi: Formula, x: np.ndarray, known: int) -> tuple[float, float]:
    """The robustness interval at step 0 of every continuation of ``x[:known]`` (``x`` of
    shape (T+1, n)), by interval arithmetic on the definitions: a predicate at a step not
    yet known is anywhere in ``(-inf, inf)``."""
    last = x.shape[0] - 1
    memo: dict = {}

    def window(interval, s):
        end = last if interval.end is None else min(s + interval.end, last)
        return range(s + interval.start, end + 1)

    def both(fn, parts):
        return fn([p[0] for p in parts]), fn([p[1] for p in parts])

    def iv(node, s):
        key = (id(node), s)
        if key not in memo:
            memo[key] = _iv(node, s)
        return memo[key]

    def _iv(node, s):
        if isinstance(node, Not):
            lo, hi = iv(node.arg, s)
            return -hi, -lo
        if isinstance(node, And | Or):
            return both(min if isinstance(node, And) else max, [iv(a, s) for a in node.args])
        if isinstance(node, Implies):
            (llo, lhi), (rlo, rhi) = iv(node.left, s), iv(node.right, s)
            return max(-lhi, rlo), max(-llo, rhi)
        if isinstance(node, Eventually):
            return both(
                lambda v: max(v, default=-math.inf),
                [iv(node.arg, t) for t in window(node.interval, s)],
            )
        if isinstance(node, Always):
            return both(
                lambda v: min(v, default=math.inf),
                [iv(node.arg, t) for t in window(node.interval, s)],
            )
        if isinstance(node, Until):
            vals = [
                both(min, [iv(node.right, t1)] + [iv(node.left, t2) for t2 in range(s, t1 + 1)])
                for t1 in window(node.interval, s)
            ]
            return both(lambda v: max(v, default=-math.inf), vals)
        if s >= known:
            return -math.inf, math.inf
        value = naive_robustness(node, x, s)
        return value, value

    return iv(phi, 0)


def random_interval(rng: np.random.Generator, horizon: int) -> tuple[int, int | None]:
    a = int(rng.integers(0, horizon + 3))
    if rng.random() < 0.2:
        return (a, None)
    return (a, a + int(rng.integers(0, horizon + 3)))


def random_predicate(rng: np.random.Generator, n: int, geometric: bool):
    kind = rng.integers(0, 4) if geometric else 0
    if kind <= 1:
        op = ">" if rng.random() < 0.5 else "<"
        return comparison(int(rng.integers(0, n)), op, float(np.round(rng.normal(), 3)))
    if kind == 2:
        lo = rng.normal(size=2) - 0.5
        return Box(lo, lo + rng.uniform(0.3, 2.0, size=2), dims=(0, 1))
    return Circle(rng.normal(size=2), float(rng.uniform(0.2, 1.5)), inside=bool(rng.random() < 0.5))


OPERATORS = ("not", "and", "or", "implies", "eventually", "always", "until")


def path_start_sums(phi: Formula) -> list[int]:
    """For every root-to-predicate path, the first step at which the predicate is evaluated
    when ``phi`` is evaluated at step 0: the interval starts along the path added up, except
    on the edge to Until's left operand, which is needed from Until's own step on."""
    sums = []
    stack = [(phi, 0)]
    while stack:
        node, first = stack.pop()
        if not node.children:
            sums.append(first)
        elif isinstance(node, Until):
            stack += [(node.left, first), (node.right, first + node.interval.start)]
        else:
            start = node.interval.start if isinstance(node, (Eventually, Always)) else 0
            stack += [(c, first + start) for c in node.children]
    return sums


def random_formula(
    rng: np.random.Generator,
    depth: int,
    n: int,
    horizon: int,
    *,
    geometric: bool = True,
    rtamt_until: bool = False,
) -> Formula:
    """A random formula of depth at most ``depth`` using every operator, that can be
    evaluated on ``horizon + 1`` steps (no window is empty at step 0; windows at later steps
    can be, and windows are often cut at the last step).

    With ``rtamt_until`` every Until has the form ``(l | r) U r``, where the paper's semantics
    and RTAMT's (which leaves ``t1`` out of the left operand's window) coincide.
    """
    while True:
        phi = _random_formula(rng, depth, n, horizon, geometric, rtamt_until)
        if max(path_start_sums(phi)) <= horizon:
            return phi


def _random_formula(
    rng: np.random.Generator,
    depth: int,
    n: int,
    horizon: int,
    geometric: bool,
    rtamt_until: bool,
) -> Formula:
    if depth <= 1 or rng.random() < 0.15:
        return random_predicate(rng, n, geometric)

    def sub():
        return _random_formula(rng, depth - 1, n, horizon, geometric, rtamt_until)

    op = OPERATORS[int(rng.integers(0, len(OPERATORS)))]
    if op == "not":
        return Not(sub())
    if op in ("and", "or"):
        args = [sub() for _ in range(int(rng.integers(2, 4)))]
        return And(*args) if op == "and" else Or(*args)
    if op == "implies":
        return Implies(sub(), sub())
    if op == "eventually":
        return Eventually(sub(), random_interval(rng, horizon))
    if op == "always":
        return Always(sub(), random_interval(rng, horizon))
    right = sub()
    left = Or(sub(), right) if rtamt_until else sub()
    return Until(left, right, random_interval(rng, horizon))


def smooth_error_bound(phi: Formula, horizon: int, k: float) -> float:
    """An upper bound on |Smooth(k) - Exact| at any step, from max <= LSE <= max + log(n)/k
    and the 1-Lipschitz property of min and max in the sup norm."""
    child = max((smooth_error_bound(c, horizon, k) for c in phi.children), default=0.0)
    if isinstance(phi, Box):
        return math.log(2 * len(phi.dims)) / k
    if isinstance(phi, (And, Or)):
        return child + math.log(len(phi.args)) / k
    if isinstance(phi, Implies):
        return child + math.log(2) / k
    if isinstance(phi, (Eventually, Always)):
        a, b = phi.interval.window(horizon)
        return child + math.log(max(b - a + 1, 1)) / k
    if isinstance(phi, Until):
        a, b = phi.interval.window(horizon)
        return child + (math.log(b + 2) + math.log(max(b - a + 1, 1))) / k
    return child


def formula_trees(max_start: int, max_children: int):
    """The extension step of ``st.recursive(atoms, formula_trees(...), max_leaves=...)``:
    every operator over ``children``, with n-ary operators of 2 to ``max_children`` operands
    and intervals ``[a, a + b]`` or ``[a, inf)`` with ``a, b <= max_start``."""
    intervals = st.tuples(st.integers(0, max_start), st.integers(0, max_start) | st.none()).map(
        lambda ab: (ab[0], None if ab[1] is None else ab[0] + ab[1])
    )

    def extend(children):
        pairs = st.lists(children, min_size=2, max_size=max_children)
        return st.one_of(
            st.builds(Not, children),
            pairs.map(lambda a: And(*a)),
            pairs.map(lambda a: Or(*a)),
            st.builds(Implies, children, children),
            st.builds(Eventually, children, intervals),
            st.builds(Always, children, intervals),
            st.builds(Until, children, children, intervals),
        )

    return extend


def comparison_atoms(named, width: int):
    """A strategy of predicates: one of ``named`` or a comparison ``x[i] > c`` / ``< c`` with
    ``i <= width`` and any finite ``c``."""
    return st.sampled_from(list(named)) | st.builds(
        comparison,
        st.integers(0, width),
        st.sampled_from([">", "<"]),
        st.floats(allow_nan=False, allow_infinity=False, width=64),
    )
