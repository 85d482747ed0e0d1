"""The environment schema: object sets, their encodings by hand, and pooling per set."""

import numpy as np
import pytest
import torch

from stlsynth.environment import Environment, ObjectSet, object_inputs
from stlsynth.models import DeepSetsClassifier, RNNController

SETS = Environment(
    (ObjectSet("walls", "box", 2), ObjectSet("targets", "point", 3), ObjectSet("rocks", "disc", 1))
)


def test_the_schema_lays_the_sets_out_row_after_row_padded_to_the_widest_kind():
    assert (SETS.n_rows, SETS.width) == (6, 4)
    assert [SETS.rows(n) for n in ("walls", "targets", "rocks")] == [
        slice(0, 2),
        slice(2, 5),
        slice(5, 6),
    ]
    params = torch.arange(6 * 4, dtype=torch.float64).reshape(1, 6, 4)
    walls, targets, rocks = SETS.split(params)
    assert walls.shape == (1, 2, 4) and targets.shape == (1, 3, 2) and rocks.shape == (1, 1, 3)
    torch.testing.assert_close(targets, params[:, 2:5, :2])
    assert Environment.from_description(SETS.describe()) == SETS


@pytest.mark.parametrize(
    ("kind", "size", "problem"),
    [("blob", None, "unknown kind"), ("vector", None, "needs a size"), ("box", 3, "has 4")],
)
def test_a_kind_without_a_feature_size_is_refused(kind, size, problem):
    with pytest.raises(ValueError, match=problem):
        ObjectSet("x", kind, 1, 2, size)


def test_box_and_point_encodings_by_hand():
    # Robot at (1, 1). Box [2, 4] x [0, 1]: centre offset (2, -0.5), half sides (1, 0.5),
    # 1 outside. Box [0, 3] x [0, 2] contains it: depth -min(1, 2, 1, 1) = -1.
    p = torch.tensor([[1.0, 1.0]], dtype=torch.float64)
    boxes = torch.tensor([[[2.0, 0.0, 4.0, 1.0], [0.0, 0.0, 3.0, 2.0]]], dtype=torch.float64)
    z = object_inputs(ObjectSet("b", "box", 2), p, None, boxes)
    want = [[2.0, -0.5, 1.0, 0.5, 1.0], [0.5, 0.0, 1.5, 1.0, -1.0]]
    torch.testing.assert_close(z[0], torch.tensor(want, dtype=torch.float64))
    # A point at (4, 5): offset (3, 4), distance 5; heading pi/2 puts it 4 ahead, 3 right.
    pts = torch.tensor([[[4.0, 5.0]]], dtype=torch.float64)
    heading = torch.tensor([torch.pi / 2], dtype=torch.float64)
    z = object_inputs(ObjectSet("t", "point", 1), p, heading, pts)
    torch.testing.assert_close(
        z[0, 0], torch.tensor([3.0, 4.0, 5.0, 4.0, -3.0], dtype=torch.float64)
    )


def test_a_spatial_set_in_another_dimension_than_the_position_is_refused():
    with pytest.raises(ValueError, match="3 dimensions"):
        object_inputs(ObjectSet("b", "disc", 1, 3), torch.zeros(1, 2), None, torch.zeros(1, 1, 4))


def _instances(seed):
    g = torch.Generator().manual_seed(seed)
    x0 = torch.randn(4, 4, generator=g)
    params = torch.rand(4, SETS.n_rows, SETS.width, generator=g) * 5
    params[:, :2, 2:] += params[:, :2, :2]  # boxes: upper corner above lower
    return x0, params


def _models():
    torch.manual_seed(0)
    clf = DeepSetsClassifier(4, 3, hidden_a=(8,), hidden_b=(8,), environment=SETS.describe())
    ctl = RNNController(
        4, 2, (-1.0, -1.0), (1.0, 1.0), hidden=8, environment=SETS.describe(), obstacle_features=4
    )
    return clf, ctl


def test_classifier_and_controller_are_invariant_within_a_set_and_not_across_sets():
    clf, ctl = _models()
    x0, params = _instances(1)
    state = ctl.initial_state(x0, params)
    within = params[:, [1, 0, 4, 2, 3, 5]]  # walls swapped, targets rotated
    torch.testing.assert_close(clf(x0, within), clf(x0, params), rtol=0, atol=0)
    torch.testing.assert_close(ctl.step(x0, within, state)[0], ctl.step(x0, params, state)[0])
    # A target and a wall exchange rows (their first two features): the sets differ now.
    across = params.clone()
    across[:, [0, 2], :2] = params[:, [2, 0], :2]
    assert not torch.allclose(clf(x0, across), clf(x0, params))
    assert not torch.allclose(ctl.step(x0, across, state)[0], ctl.step(x0, params, state)[0])


def test_the_default_schema_of_a_scenario_is_one_set_of_discs():
    env = Environment.of_width(3, 2, 5)
    assert env.sets == (ObjectSet("obstacles", "disc", 5, 2),)
    assert Environment.of_width(4, 2).sets[0].kind == "vector"
    assert np.isclose(Environment(()).width, 0)
