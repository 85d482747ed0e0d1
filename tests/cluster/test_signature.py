"""Signatures of trajectories under their specification: hand-built paths name the option
they take and the step, a property over object sets, planted modes recovered as clusters,
the merge of rare signatures, and the configuration refusing a specification without a
choice."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sklearn.metrics import adjusted_rand_score

from stlsynth.cluster import (
    ChoicePoint,
    Signature,
    choice_points,
    cluster_signatures,
    signature,
)
from stlsynth.config import config_from_dict, read_config_dict, with_overrides
from stlsynth.errors import ConfigError
from stlsynth.experiment import check_config
from stlsynth.stl import AnyOf, Box, parse

ROOT = Path(__file__).resolve().parents[2]
FAR = (50.0, 50.0)


def unit_box(x: float, y: float, name: str | None = None) -> Box:
    """The box ``[x, x + 1] x [y, y + 1]``."""
    return Box((x, y), (x + 1.0, y + 1.0), name=name)


def path(points: dict[int, tuple[float, float]], steps: int) -> np.ndarray:
    """One planar trajectory (1, steps, 2): ``points[k]`` at step ``k``, FAR elsewhere."""
    X = np.tile(np.array(FAR), (1, steps, 1))
    for k, p in points.items():
        X[0, k] = p
    return X


def test_a_path_into_the_second_goal_only_takes_the_second_disjunct():
    goals = {"goal1": unit_box(0.0, 0.0), "goal2": unit_box(6.0, 0.0)}
    spec = parse("F[0,10] goal1 | F[0,10] goal2", predicates=goals)
    # x = k + 1.5 at step k along y = 0.5: inside goal2 (6 < x < 7) at step 5 only
    # (x = 6.5, margin 0.5), never inside goal1 (x > 1).
    X = np.zeros((1, 11, 2))
    X[0, :, 0] = np.arange(11) + 1.5
    X[0, :, 1] = 0.5
    sig = signature(spec, X)
    assert sig.paths == ("spec",)
    assert sig.points[0].text == "F[0,10] goal1 | F[0,10] goal2"
    # The option F[0,10] goal2 is read through goal2: satisfied first when the path enters
    # it (x = 6.5 at step 5), not at step 0 where the F holds.
    assert sig.chosen.tolist() == [[1]] and sig.first.tolist() == [[5]]
    assert sig.n_steps == 11


def test_the_member_satisfied_first_is_taken_not_the_first_member():
    members = tuple(unit_box(3.0 * i, 0.0) for i in range(3))
    spec = parse("F[0,10] targets", predicates={"targets": AnyOf(members, name="targets")})
    X = path({7: (0.5, 0.5), 3: (6.5, 0.5)}, 11)  # member 0 at step 7, member 2 at step 3
    sig = signature(spec, X)
    assert sig.points[0].text == "targets" and sig.points[0].path == "spec.arg"
    assert sig.chosen.tolist() == [[2]] and sig.first.tolist() == [[3]]


def test_a_tie_in_the_first_step_goes_to_the_highest_peak():
    # Both boxes hold (0.5, 0.5) at step 2: margin 0.5 in the unit box, 0.3 in the wide
    # one [0.2, 3] x [0.2, 3], whose peak 1.4 at step 5 (at (1.6, 1.6)) is the larger.
    boxes = (unit_box(0.0, 0.0), Box((0.2, 0.2), (3.0, 3.0)))
    spec = parse("F[0,6] set", predicates={"set": AnyOf(boxes, name="set")})
    sig = signature(spec, path({2: (0.5, 0.5), 5: (1.6, 1.6)}, 7))
    assert sig.chosen.tolist() == [[1]] and sig.first.tolist() == [[2]]


def test_no_option_satisfied_takes_the_nearest_and_has_no_first_step():
    # Never inside: at (2.5, 0.5) the margin to unit box 0 is -1.5, to box 1 at x = 3 -0.5.
    spec = parse("F[0,4] a | F[0,4] b", predicates={"a": unit_box(0, 0), "b": unit_box(3, 0)})
    sig = signature(spec, path({1: (2.5, 0.5)}, 5))
    assert sig.chosen.tolist() == [[1]] and sig.first.tolist() == [[-1]]


def test_only_the_steps_inside_the_window_count():
    spec = parse("F[2,4] (a | b)", predicates={"a": unit_box(0, 0), "b": unit_box(3, 0)})
    (point,) = choice_points(spec, 8)
    assert point.steps.tolist() == [False, False, True, True, True, False, False, False]
    # Inside a at step 1 (before the window) and step 6 (after it), inside b at step 4.
    X = path({1: (0.5, 0.5), 4: (3.5, 0.5), 6: (0.5, 0.5)}, 8)
    sig = signature(spec, X)
    assert sig.chosen.tolist() == [[1]] and sig.first.tolist() == [[4]]
    # Nested windows add up: G[0,2] at step 0 reads F[1,2] at 0..2, which reads 1..4;
    # the right operand of U[1,3] is read at 1..3, the left one at 0..3.
    nested = parse("G[0,2] F[1,2] (a | b)", predicates={"a": unit_box(0, 0), "b": unit_box(3, 0)})
    assert np.flatnonzero(choice_points(nested, 8)[0].steps).tolist() == [1, 2, 3, 4]
    preds = {"a": unit_box(0, 0), "b": unit_box(3, 0), "c": unit_box(6, 0), "d": unit_box(9, 0)}
    until = choice_points(parse("(c | d) U[1,3] (a | b)", predicates=preds), 8)
    assert [np.flatnonzero(p.steps).tolist() for p in until] == [[0, 1, 2, 3], [1, 2, 3]]


def test_dwelling_options_are_satisfied_first_where_the_dwell_starts():
    # stlpy's either-or: G[0,2] target_one | G[0,2] target_two under F[0,6].
    preds = {"t1": unit_box(0, 0), "t2": unit_box(3, 0)}
    spec = parse("F[0,6] (G[0,2] t1 | G[0,2] t2)", predicates=preds)
    inside = {k: (3.5, 0.5) for k in (2, 4, 5, 6)} | {1: (0.5, 0.5)}
    sig = signature(spec, path(inside, 9))
    # G[0,2] t2 first holds at step 4 (steps 4, 5, 6 inside); G[0,2] t1 never does.
    assert sig.chosen.tolist() == [[1]] and sig.first.tolist() == [[4]]


def test_negations_decide_what_a_choice_is():
    preds = {"a": unit_box(0, 0), "b": unit_box(3, 0), "c": unit_box(6, 0)}
    obstacles = AnyOf((unit_box(0, 5), unit_box(3, 5)), name="obstacles")
    # Avoiding a union, or every object of a set, chooses nothing.
    assert choice_points(parse("G[0,4] !(a | b)", predicates=preds), 5) == ()
    spec = parse("F[0,4] c & G[0,4] !obstacles", predicates={**preds, "obstacles": obstacles})
    assert choice_points(spec, 5) == ()
    # A negated conjunction and an implication are choices, of negated options.
    (neg,) = choice_points(parse("!(a & b)", predicates=preds), 5)
    assert neg.path == "spec.arg" and neg.negated == (True, True)
    (imp,) = choice_points(parse("a -> b", predicates=preds), 5)
    assert imp.negated == (True, False) and [str(o) for o in imp.options] == ["a", "b"]
    # !(G[0,4] !a & G[0,4] !b) = F a | F b: entering b at step 3 takes option 1 at step 3.
    spec = parse("!(G[0,4] !a & G[0,4] !b)", predicates=preds)
    sig = signature(spec, path({3: (3.5, 0.5)}, 5))
    assert sig.chosen.tolist() == [[1]] and sig.first.tolist() == [[3]]


def test_a_choice_inside_an_option_not_taken_is_inactive():
    preds = {"a": unit_box(0, 0), "b": unit_box(3, 0), "c": unit_box(6, 0)}
    spec = parse("F[0,6] a | F[0,6] (b | c)", predicates=preds)
    outer, inner = choice_points(spec, 7)
    assert inner.parent == (0, 1) and outer.parent is None
    X = np.concatenate([path({2: (0.5, 0.5)}, 7), path({1: (6.5, 0.5)}, 7)])
    sig = signature(spec, X)
    assert sig.chosen.tolist() == [[0, -1], [1, 1]]
    assert sig.first.tolist() == [[2, -1], [1, 1]]


@settings(max_examples=40, deadline=None)
@given(
    m=st.integers(2, 5),
    data=st.data(),
)
def test_a_path_inside_one_member_and_no_other_has_its_signature(m, data):
    members = tuple(unit_box(3.0 * i, 0.0) for i in range(m))
    spec = parse("F[0,9] set", predicates={"set": AnyOf(members, name="set")})
    j = data.draw(st.integers(0, m - 1))
    steps = data.draw(st.sets(st.integers(0, 9), min_size=1))
    offsets = st.floats(0.01, 0.99)
    inside = {k: (3.0 * j + data.draw(offsets), data.draw(offsets)) for k in steps}
    sig = signature(spec, path(inside, 10))
    assert sig.chosen.tolist() == [[j]] and sig.first.tolist() == [[min(steps)]]


def planted(rng: np.random.Generator, counts: dict[tuple[int, int], int]):
    """Trajectories (N, 21, 2) that visit target i of group 1 at a random step, then target
    j of group 2, for each mode (i, j) ``counts[(i, j)]`` times; and their modes (N,)."""
    X, modes = [], []
    for mode, (i, j) in enumerate(counts):
        for _ in range(counts[(i, j)]):
            k1, k2 = rng.integers(1, 10), rng.integers(11, 20)
            X.append(path({k1: (3.0 * i + 0.5, 0.5), k2: (3.0 * j + 0.5, 6.5)}, 21)[0])
            modes.append(mode)
    return np.stack(X), np.array(modes)


def test_planted_modes_are_recovered_exactly():
    group1 = AnyOf((unit_box(0, 0), unit_box(3, 0)), name="group1")
    group2 = AnyOf((unit_box(0, 6), unit_box(3, 6)), name="group2")
    spec = parse("F[0,20] group1 & F[0,20] group2", predicates={"group1": group1, "group2": group2})
    counts = {(0, 0): 40, (0, 1): 25, (1, 0): 20, (1, 1): 15}
    X, modes = planted(np.random.default_rng(0), counts)
    found = cluster_signatures(signature(spec, X), min_share=0.05)
    assert adjusted_rand_score(modes, found.labels) == 1.0
    assert found.sizes.tolist() == [40, 25, 20, 15] and found.n_distinct == 4
    assert found.keys.tolist() == [[0, 0], [0, 1], [1, 0], [1, 1]]


def hand_signature(chosen: list[list[int]], first: list[list[int]], n_steps: int) -> Signature:
    points = tuple(
        ChoicePoint(f"p{i}", f"p{i}", (), (), np.ones(n_steps, bool), None)
        for i in range(len(chosen[0]))
    )
    return Signature(points, np.array(chosen), np.array(first), n_steps)


def test_a_rare_signature_joins_the_nearest_frequent_one():
    # A = (0, 0) x 6 at steps (2, 2), B = (1, 1) x 3 at (8, 8); C = (0, 1) once, one choice
    # away from each, at (7, 9): distance 5 + 7 = 12 to A, 1 + 1 = 2 to B: C joins B.
    # D = (1, 0) once at (2, -1): never counts as T + 1 = 10: 0 + 8 to A, 6 + 2 to B:
    # a tie, won by the larger cluster A.
    chosen = [[0, 0]] * 6 + [[1, 1]] * 3 + [[0, 1], [1, 0]]
    first = [[2, 2]] * 6 + [[8, 8]] * 3 + [[7, 9], [2, -1]]
    found = cluster_signatures(hand_signature(chosen, first, 10), min_share=0.2)
    assert found.labels.tolist() == [0] * 6 + [1] * 3 + [1, 0]
    assert found.sizes.tolist() == [7, 4] and found.n_distinct == 4
    # Every signature its own cluster at min_share 0; the order tells ties apart.
    assert len(cluster_signatures(hand_signature(chosen, first, 10), 0.0).sizes) == 4
    twins = hand_signature([[0, 0], [0, 0], [0, 0]], [[1, 2], [2, 1], [3, 3]], 5)
    assert twins.order().tolist() == [[0, 1], [1, 0], [0, 0]]
    assert cluster_signatures(twins, 0.0).sizes.tolist() == [3]
    assert cluster_signatures(twins, 0.0, order=True).sizes.tolist() == [1, 1, 1]
    with pytest.raises(ConfigError, match=r"min_share must lie in \[0, 1\], got 1.5"):
        cluster_signatures(twins, 1.5)


def test_the_signature_feature_needs_a_specification_with_a_choice(tmp_path):
    data = read_config_dict(ROOT / "configs" / "stlpy_reach_avoid.toml")
    bad = with_overrides(data, ["cluster.features=signature"])
    with pytest.raises(ConfigError, match=r'^cluster\.features is "signature", but'):
        check_config(config_from_dict(bad))
    # The command line says so in one line and exits 2 before it writes anything.
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "stlsynth", "run", "--config", "stlpy_reach_avoid"]
    cmd += ["--out", str(out), "--set", "cluster.features=signature"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 2 and not out.exists()
    assert proc.stderr.strip().count("\n") == 0 and "cluster.features" in proc.stderr
    # A specification with a disjunction or a set of targets passes.
    either = read_config_dict(ROOT / "configs" / "stlpy_either_or.toml")
    assert config_from_dict(with_overrides(either, ["cluster.features=signature"]))
