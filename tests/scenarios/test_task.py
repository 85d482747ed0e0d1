"""Tasks defined by data: the same draws and specification as a Python scenario, the built-in
stlpy family against stlpy's own robustness, and every bad input one line naming its key."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from stlsynth.builtin_configs import config_path
from stlsynth.config import load_config
from stlsynth.errors import ConfigError
from stlsynth.experiment import load_experiment
from stlsynth.scenarios import ReachViaTransit, Task, build_scenario
from stlsynth.stl import robustness
from stlsynth.systems import DoubleIntegrator

DATA = Path(__file__).parent / "data"
STLPY = [
    "reach_avoid",
    "either_or",
    "narrow_passage",
    "random_multitarget",
    "nonlinear_reach_avoid",
]


def _task(path) -> Task:
    return build_scenario(load_config(path).scenario)


def _signals(scenario, n, seed):
    """Random walks over the workspace: every predicate takes both signs on some of them."""
    rng = np.random.default_rng(seed)
    (x0, y0), (x1, y1) = scenario.workspace
    T, n_x = scenario.horizon, scenario.system.n_x
    start = rng.uniform([x0, y0], [x1, y1], (n, 1, 2))
    steps = rng.normal(0, (x1 - x0) / 10, (n, T + 1, 2))
    steps[:, 0] = 0
    X = rng.normal(0, 1, (n, T + 1, n_x))
    X[..., :2] = start + np.cumsum(steps, 1)
    return X


def test_the_paper_scenario_as_data_draws_the_same_instances_and_specification():
    python, data = ReachViaTransit(), _task(DATA / "reach_via_transit_task.toml")
    a = python.instances(7, "solve", range(300))
    b = data.instances(7, "solve", range(300))
    np.testing.assert_array_equal(a.x0, b.x0)
    np.testing.assert_array_equal(a.params, b.params)
    assert data.spec_text() == python.spec_text()
    X = torch.as_tensor(_signals(python, 64, 1))
    P = torch.as_tensor(a.params[:64])
    torch.testing.assert_close(
        robustness(data.spec(P), X), robustness(python.spec(P), X), rtol=0, atol=1e-12
    )
    u = torch.randn(8, 25, 2, dtype=torch.float64)
    torch.testing.assert_close(data.control_cost(u), python.control_cost(u))
    # The proofs too, where there are some: unfiltered draws, a disc moved ahead of every
    # third vehicle.
    c = ReachViaTransit(reject_infeasible=False).instances(3, "test", range(300))
    params = c.params.copy()
    heading = np.stack([np.cos(c.x0[::3, 2]), np.sin(c.x0[::3, 2])], -1)
    params[::3, 0, :2] = c.x0[::3, :2] + 2.0 * c.x0[::3, 3:4] * heading
    proof = python.proven_infeasible(c.x0, params)
    np.testing.assert_array_equal(data.proven_infeasible(c.x0, params), proof)
    assert proof.sum() >= 10
    # Against the hulls alone (every disc is forbidden at every step of this specification).
    hulls = [data.system.position_hulls(x, 8) for x in c.x0]
    alone = [
        any((np.linalg.norm(h[None] - p[:, None, :2], axis=-1).max(1) < p[:, 2]).any() for h in hs)
        for hs, p in zip(hulls, params)
    ]
    np.testing.assert_array_equal(proof, alone)


def test_the_same_task_in_python_and_in_toml_is_the_same_scenario():
    toml = _task(config_path("stlpy_reach_avoid"))
    python = Task(
        specification="F[0,15] goal & G[0,15] !obstacle",
        system=DoubleIntegrator(2, 0.5),
        horizon=15,
        initial={"low": [0, 1, 0, 0], "high": [2, 3, 0, 0]},
        regions={"goal": {"box": [[7, 8], [8, 9]]}},
        workspace=((0, 0), (10, 10)),
        distance_to="goal",
        guide=[["goal"]],
        objects={
            "obstacle": {
                "kind": "box",
                "center": [[3, 4], [5, 6]],
                "size": [[2, 2], [2, 2]],
                "clear_of": ["goal"],
                "gap": 0.5,
                "start_clearance": 0.5,
                "obstacle": True,
            }
        },
    )
    a, b = toml.instances(3, "solve", range(100)), python.instances(3, "solve", range(100))
    np.testing.assert_array_equal(a.x0, b.x0)
    np.testing.assert_array_equal(a.params, b.params)
    X = torch.as_tensor(_signals(toml, 32, 2))
    P = torch.as_tensor(a.params[:32])
    torch.testing.assert_close(robustness(python.spec(P), X), robustness(toml.spec(P), X))


def _corners(row):
    """stlpy's (x_min, x_max, y_min, y_max) of a box row [lo_x, lo_y, hi_x, hi_y]."""
    return (row[0], row[2], row[1], row[3])


def _stlpy_spec(name, params):
    """stlpy's specification of its benchmark ``name`` on the map of one instance."""
    bench = pytest.importorskip("stlpy.benchmarks")
    if name == "reach_avoid":
        return bench.ReachAvoid((7, 8, 8, 9), _corners(params[0]), 15).GetSpecification()
    if name == "either_or":
        spec = bench.EitherOr(
            (7, 8, 8, 9), (1, 2, 6, 7), (7, 8, 4.5, 5.5), _corners(params[0]), 20, 5
        )
        return spec.GetSpecification()
    if name == "narrow_passage":
        scenario = bench.NarrowPassage(25)
        scenario.obstacles = [_corners(r) for r in params]
        return scenario.GetSpecification()
    if name == "random_multitarget":
        scenario = bench.RandomMultitarget(1, 3, 2, 25, seed=0)
        scenario.obstacles = [_corners(params[0])]
        scenario.targets = [[_corners(params[1 + 2 * g + j]) for j in range(2)] for g in range(3)]
        return scenario.GetSpecification()
    # stlpy's disc predicate is r^2 - |p - c|^2; stlsynth's the signed distance r - |p - c|:
    # the same specification over stlpy's nonlinear predicates of stlsynth's function.
    from stlpy.STL import NonlinearPredicate

    def disc(c, r):
        return NonlinearPredicate(lambda y: r - math.hypot(y[0] - c[0], y[1] - c[1]), 3)

    obstacle = disc(params[0, :2], params[0, 2])
    return obstacle.negation().always(0, 20) & disc((7.5, 8.5), 0.75).eventually(0, 20)


@pytest.mark.parametrize("name", STLPY)
def test_every_stlpy_scenario_has_stlpys_robustness(name):
    scenario = _task(config_path(f"stlpy_{name}"))
    inst = scenario.instances(0, "solve", range(6))
    X = _signals(scenario, 40, 3)
    for i in range(len(inst.x0)):
        spec = _stlpy_spec(name, inst.params[i])
        # stlpy's signals are the outputs y = [x, u] of its systems (the double integrator's).
        y = np.concatenate([X, np.zeros((*X.shape[:2], 2))], -1) if X.shape[2] == 4 else X
        want = np.array([float(np.ravel(spec.robustness(s.T, 0))[0]) for s in y])
        got = robustness(scenario.spec(inst.params[i]), torch.as_tensor(X)).numpy()
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
        assert np.isfinite(want).all() and np.ptp(want) > 0.1


def test_stlpys_own_unicycle_reach_avoid_agrees_on_satisfaction():
    bench = pytest.importorskip("stlpy.benchmarks")
    scenario = _task(config_path("stlpy_nonlinear_reach_avoid"))
    params = np.array([[3.5, 5.0, 1.5]])
    theirs = bench.NonlinearReachAvoid((7.5, 8.5), 0.75, (3.5, 5.0), 1.5, 20).GetSpecification()
    X = _signals(scenario, 200, 4)
    want = np.array([float(np.ravel(theirs.robustness(s.T, 0))[0]) for s in X])
    got = robustness(scenario.spec(params), torch.as_tensor(X)).numpy()
    sure = np.abs(got) > 1e-6
    np.testing.assert_array_equal(np.sign(got[sure]), np.sign(want[sure]))


def test_the_unicycle_steps_as_stlpys():
    systems = pytest.importorskip("stlpy.systems")
    theirs = systems.Unicycle(dt=0.1)
    ours = _task(config_path("stlpy_nonlinear_reach_avoid")).system
    rng = np.random.default_rng(0)
    x, u = rng.normal(size=(20, 3)), rng.normal(size=(20, 2)) * 3
    got = ours.step(torch.as_tensor(x), torch.as_tensor(u)).numpy()
    want = np.stack([theirs.f(xi, ui) for xi, ui in zip(x, u)])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", STLPY)
def test_the_sampler_keeps_every_gap_it_promises(name):
    scenario = _task(config_path(f"stlpy_{name}"))
    inst = scenario.sample(200, np.random.default_rng(1))
    pos = inst.x0[:, :2]
    env = scenario.environment()
    for n, sampler in scenario.layout.samplers.items():
        rows = inst.params[:, env.rows(n)]
        if sampler.kind == "box":
            lo, hi = rows[..., :2], rows[..., 2:4]
            gap = np.maximum(np.maximum(lo - pos[:, None], pos[:, None] - hi), 0)
            inside = ((pos[:, None] > lo) & (pos[:, None] < hi)).all(-1)
            assert not inside.any()
            assert (np.linalg.norm(gap, axis=-1) >= sampler.start_clearance).all()
        else:
            dist = np.linalg.norm(rows[..., :2] - pos[:, None], axis=-1) - rows[..., 2]
            assert (dist >= sampler.start_clearance).all()


def test_double_integrator_positions_are_its_first_dim_components():
    assert [DoubleIntegrator(d).position_dims for d in (1, 2, 3)] == [(0,), (0, 1), (0, 1, 2)]


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_double_integrator_reachable_boxes_contain_random_controls_and_their_corners_are_reached(
    dim,
):
    system = DoubleIntegrator(dim, 0.5)
    rng = np.random.default_rng(dim)
    x0 = rng.normal(size=2 * dim)
    hulls = system.position_hulls(x0, 6)
    u = rng.uniform(-0.5, 0.5, (500, 6, dim))
    x = torch.as_tensor(np.broadcast_to(x0, (500, 2 * dim)).copy())
    for k in range(6):
        x = system.step(x, torch.as_tensor(u[:, k]))
        lo, hi = hulls[k].min(0), hulls[k].max(0)
        assert ((x[:, :dim].numpy() >= lo - 1e-12) & (x[:, :dim].numpy() <= hi + 1e-12)).all()
    # Full thrust one way reaches a corner exactly.
    x = torch.as_tensor(x0[None])
    for _ in range(6):
        x = system.step(x, torch.full((1, dim), 0.5, dtype=torch.float64))
    np.testing.assert_allclose(x[0, :dim].numpy(), hulls[5].max(0), rtol=0, atol=1e-12)


def _config_text(**scenario):
    base = {
        "name": '"task"',
        "horizon": "15",
        "specification": '"F[0,15] goal & G[0,15] !obstacles"',
        "system": '{kind = "double_integrator"}',
        "regions": "{goal = {box = [[7, 8], [8, 9]]}}",
        "objects": '{obstacles = {kind = "disc", count = 2, center = [[2, 2], [5, 5]]}}',
    }
    base.update(scenario)
    return "[scenario]\n" + "".join(f"{k} = {v}\n" for k, v in base.items())


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"system": '{kind = "hovercraft"}'}, "scenario.system.kind: unknown system 'hovercraft'"),
        ({"specification": '"F[0,15] goal & G[0,15] !lava"'}, "scenario.specification:"),
        (
            {"objects": '{obstacles = {kind = "blob", count = 1}}'},
            "scenario.objects.obstacles.kind must be disc, box or point",
        ),
        ({"specification": '"F[0,30] goal"'}, "needs 30 steps, more than the horizon 15"),
        (
            {"objects": '{obstacles = {kind = "disc", count = -1}}'},
            "scenario.objects.obstacles.count must be a number 0..1000 or [min, max]",
        ),
        ({"initial": "{low = [0, 0]}"}, "scenario.initial.low must be 4 finite numbers"),
        ({"regions": "{goal = {ball = [1, 2, 3]}}"}, "scenario.regions.goal must be"),
    ],
)
def test_bad_tasks_are_one_line_naming_the_key(tmp_path, change, message):
    path = tmp_path / "bad.toml"
    path.write_text(_config_text(**change))
    with pytest.raises(ConfigError) as err:
        load_experiment(path)
    text = str(err.value)
    assert message in text and "\n" not in text


def test_a_sampler_that_cannot_place_its_objects_names_the_set():
    scenario = Task(
        specification="F[0,15] goal",
        horizon=15,
        regions={"goal": {"box": [[7, 8], [8, 9]]}},
        objects={
            "obstacles": {"kind": "disc", "count": 50, "center": [[2, 2], [3, 3]], "radius": [1, 1]}
        },
        max_tries=200,
    )
    with pytest.raises(ConfigError, match=r"scenario.objects.obstacles: could not place 50 discs"):
        scenario.sample(1, np.random.default_rng(0))


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"system": '{kind = "hovercraft"}'}, "scenario.system.kind: unknown system"),
        ({"specification": '"F[0,15] goal & G[0,15] !lava"'}, "unknown predicate 'lava'"),
        ({"objects": '{obstacles = {kind = "blob"}}'}, "scenario.objects.obstacles.kind"),
        ({"specification": '"F[0,30] goal"'}, "more than the horizon 15"),
        (
            {
                "objects": '{obstacles = {kind = "disc", count = 40, center = [[2, 2], [3, 3]], '
                "radius = [1, 1]}}",
                "max_tries": "100",
            },
            "scenario.objects.obstacles: could not place 40 discs",
        ),
    ],
)
def test_a_bad_task_through_the_cli_is_one_line_exit_2_and_writes_nothing(
    tmp_path, change, message
):
    import subprocess
    import sys

    path = tmp_path / "bad.toml"
    path.write_text(_config_text(**change) + "[solve]\nn = 4\nworkers = 1\n")
    run = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "stlsynth", "solve", "--config", str(path), "--out", str(run)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], proc.stderr
    assert not run.exists()


def _box_task(spec, obstacle=True, **extra):
    return Task(
        specification=spec,
        horizon=10,
        system={"kind": "double_integrator", "dim": 2, "bound": 0.1},
        initial={"low": [0, 0, 3, 3], "high": [0, 0, 3, 3]},
        regions={"goal": {"box": [[9, 9], [10, 10]]}},
        objects={
            "o": {
                "kind": "box",
                "center": [[3, 3], [3, 3]],
                "size": [[1, 1], [1, 1]],
                "obstacle": obstacle,
            }
        },
        reject_infeasible=False,
        **extra,
    )


def test_an_infeasibility_proof_holds_only_where_the_specification_forbids_the_obstacle():
    # From the origin at velocity (3, 3) with thrust 0.1 the robot is inside the box at
    # step 1 whatever it does: infeasible if the box is forbidden then, not if only later.
    x0, params = np.array([[0.0, 0, 3, 3]]), np.array([[[2.5, 2.5, 3.5, 3.5]]])
    always = _box_task("F[0,10] goal & G[0,10] !o")
    later = _box_task("F[0,10] goal & G[5,10] !o")
    assert always.proven_infeasible(x0, params).tolist() == [True]
    assert later.proven_infeasible(x0, params).tolist() == [False]
    with pytest.raises(ConfigError, match=r"objects\.o\.obstacle is true but the spec"):
        _box_task("F[0,10] goal & F[0,10] !o")


def test_a_set_name_is_one_predicate_and_errors_point_into_the_text_as_written():
    task = _box_task("F[0,10] goal & G[0,10] !o")
    assert str(task.spec(np.array([[2.5, 2.5, 3.5, 3.5]]))) == "F[0,10] goal & G[0,10] !o"
    with pytest.raises(ConfigError, match="column 25"):  # the n of nope, as written
        _box_task("F[0,10] goal & G[0,10] !nope", obstacle=False)
    for reserved in ("F", "x", "inf"):
        with pytest.raises(ConfigError, match=f"name '{reserved}' is not a predicate name"):
            Task(specification="F[0,5] x[0] > 1", objects={reserved: {"kind": "disc"}})


def test_tables_compare_and_hash_in_order():
    from stlsynth.validation import Table

    ab, ba = Table({"a": 1, "b": [2]}), Table({"b": [2], "a": 1})
    assert ab != ba and ab == Table({"a": 1, "b": (2,)}) and ab == {"a": 1, "b": [2]}
    assert len({ab, ba, Table({"a": 1, "b": [2]})}) == 2


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"system": {"kind": "double_integrator", "dim": 2.5}}, "scenario.system.dim must be"),
        ({"system": {"kind": "double_integrator", "bound": "x"}}, "system.bound must be a number"),
        ({"system": {"kind": "unicycle", "u_min": 3}}, "system.u_min must be a list"),
        ({"system": "hovercraft"}, "scenario.system: unknown system 'hovercraft' (known: double"),
        ({"system": "no_such_module:Craft"}, "scenario.system: "),
        ({"system": 5}, "scenario.system must be a table {kind = ...}, a system's name or a"),
        ({"initial": {"high": [-1, -1, 0, 0]}}, "initial: low [0.0, 0.0, 0.0, 0.0] exceeds"),
        ({"guide": [["none"]], "objects": {"none": {"count": 0}}}, "guide[0] names the object"),
        ({"specification": "F[0,5] t1", "objects": {"t": {"kind": "point"}}}, "points and empty"),
    ],
)
def test_wrong_types_and_unusable_names_are_one_line_naming_the_key(options, message):
    from stlsynth.config import config_from_dict

    scenario = {"name": "task", "specification": "F[0,5] x[0] > 1", **options}
    with pytest.raises(ConfigError) as info:
        build_scenario(config_from_dict({"scenario": scenario}).scenario)
    assert message in str(info.value) and "\n" not in str(info.value)


_OWN_SYSTEM = """
from dataclasses import dataclass

from stlsynth.systems import DoubleIntegrator


@dataclass(frozen=True)
class Slow(DoubleIntegrator):
    bound: float = 0.25
"""


def test_a_system_is_named_by_a_string_or_by_a_table_of_its_kind(tmp_path, monkeypatch):
    (tmp_path / "own_systems.py").write_text(_OWN_SYSTEM)
    monkeypatch.syspath_prepend(str(tmp_path))
    built = {}
    for form in ('"own_systems:Slow"', '{kind = "own_systems:Slow"}', '"double_integrator"'):
        path = tmp_path / "task.toml"
        path.write_text(_config_text(system=form))
        built[form] = _task(path).system
    slow = built['"own_systems:Slow"']
    assert type(slow).__name__ == "Slow" and (slow.dim, slow.bound) == (2, 0.25)
    assert built['{kind = "own_systems:Slow"}'] == slow
    assert built['"double_integrator"'] == DoubleIntegrator()  # its default options
    assert Task(specification="F[0,5] x[0] > 1", system="unicycle").system.n_x == 3


def test_discs_beside_boxes_are_drawn_with_their_radius_and_3d_discs_need_no_size():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    task = Task(
        specification="F[0,10] goal",
        horizon=10,
        regions={"goal": {"box": [[9, 9], [10, 10]]}},
        objects={
            "rock": {"kind": "disc", "center": [[5, 5], [5, 5]], "radius": [0.7, 0.7]},
            "wall": {"kind": "box", "center": [[1, 8], [1, 8]], "size": [[1, 1], [1, 1]]},
        },
    )
    fig, ax = plt.subplots()
    task.plot(ax, task.sample(1, np.random.default_rng(0)).params[0])
    radii = [p.radius for p in ax.patches if hasattr(p, "radius")]
    plt.close(fig)
    assert radii == [pytest.approx(0.7)]
    three = Task(
        specification="F[0,5] rock",
        horizon=5,
        system={"kind": "double_integrator", "dim": 3},
        initial={"low": [0] * 6, "high": [0] * 6},
        objects={"rock": {"kind": "disc", "center": [[1, 1, 1], [2, 2, 2]]}},
    )
    assert three.params_shape() == (1, 4)


def test_a_variable_count_repeats_the_first_object_which_changes_no_robustness():
    from stlsynth.stl import AnyOf, Box, Circle, parse

    task = Task(
        specification="F[0,10] goal & G[0,10] !rocks",
        horizon=10,
        regions={"goal": {"box": [[9, 9], [10, 10]]}},
        objects={"rocks": {"kind": "disc", "count": [1, 4], "center": [[2, 2], [8, 8]]}},
    )
    assert task.params_shape() == (4, 3)
    inst = task.sample(200, np.random.default_rng(0))
    rows = inst.params
    distinct = [len(np.unique(r, axis=0)) for r in rows]
    assert set(distinct) == {1, 2, 3, 4}  # every number in the range is drawn
    X = torch.as_tensor(_signals(task, 16, 5))
    goal = Box((9.0, 9.0), (10.0, 10.0))
    for r, n in zip(rows[:20], distinct[:20]):
        np.testing.assert_array_equal(r[n:], np.repeat(r[:1], 4 - n, 0))
        rocks = AnyOf(tuple(Circle(row[:2], row[2]) for row in r[:n]))
        alone = parse("F[0,10] goal & G[0,10] !rocks", {"goal": goal, "rocks": rocks})
        torch.testing.assert_close(robustness(task.spec(r), X), robustness(alone, X))
    with pytest.raises(ConfigError, match=r"rocks\.count must be a number 0\.\.1000 or \[min"):
        Task(specification="F[0,5] x[0] > 1", objects={"rocks": {"count": [0, 3]}})


def _stones(**extra):
    """13 random 1.2-1.6 boxes in an 8 x 8 area, with few draws: some instances cannot be
    placed, a third of them or so."""
    stones = {"kind": "box", "count": 13, "center": [[0, 0], [8, 8]], **extra}
    stones["size"] = [[1.2, 1.2], [1.6, 1.6]]
    return Task(
        specification="F[0,15] goal & G[0,15] !stones",
        horizon=15,
        regions={"goal": {"box": [[9, 9], [10, 10]]}},
        objects={"stones": stones},
        reject_infeasible=False,
        max_tries=40,
    )


def test_a_sampler_that_fails_now_and_then_is_refused_with_its_failure_rate():
    from stlsynth.scenarios import check_sampling

    with pytest.raises(ConfigError) as err:
        check_sampling(_stones(), 0, 100)
    text = str(err.value)
    failed = int(re.search(r"in (\d+) of 100 sampled instances", text).group(1))
    assert 0 < failed < 100 and "\n" not in text
    assert text.startswith("scenario.objects.stones: could not place 13 boxes")
    assert "scenario.max_tries" in text and "overlap = true" in text
    # The count is the draws that fail, one by one.
    expected = 0
    for i in range(100):
        try:
            _stones().instances(0, "sampling-check", [i])
        except ConfigError:
            expected += 1
    assert failed == expected


def test_objects_of_a_set_may_overlap_where_it_says_so():
    from stlsynth.scenarios import check_sampling

    scenario = _stones(overlap=True)
    check_sampling(scenario, 0, 50)  # every draw places its 13 boxes at the first try
    boxes = scenario.instances(0, "solve", range(20)).params  # rows: lower, upper corner
    lo, hi = boxes[..., None, :2], boxes[..., None, 2:]
    lo_t, hi_t = np.swapaxes(lo, 1, 2), np.swapaxes(hi, 1, 2)
    overlapping = ((lo < hi_t) & (lo_t < hi)).all(-1) & ~np.eye(13, dtype=bool)
    assert overlapping.any()  # some stones do overlap


def _targets(**extra):
    """Two discs and a variable number (2 to 4) of boxes, drawn around the origin."""
    return Task(
        specification="F[0,10] discs & F[0,10] boxes",
        horizon=10,
        initial={"low": [-1.0, -1.0, 0.0, 0.0], "high": [1.0, 1.0, 0.0, 0.0]},
        objects={
            "discs": {"kind": "disc", "count": 2, "center": [[-5, -5], [5, 5]], **extra},
            "boxes": {"kind": "box", "count": [2, 4], "center": [[-5, -5], [5, 5]], **extra},
        },
    )


def test_a_set_sorted_nearest_first_permutes_the_drawn_rows_and_keeps_the_robustness():
    from stlsynth.scenarios.shapes import signed_distance

    drawn = _targets().sample(40, np.random.default_rng(5))
    nearest = _targets(order="nearest").sample(40, np.random.default_rng(5))
    np.testing.assert_array_equal(nearest.x0, drawn.x0)  # the same draws, only reordered
    env = _targets().environment()
    moved = 0
    for i in range(40):
        start = nearest.x0[i, :2]
        for s in env.sets:
            a, b = drawn.params[i, env.rows(s.name)], nearest.params[i, env.rows(s.name)]
            assert set(map(tuple, a)) == set(map(tuple, b))  # padding repeats another first
            members = list(b)
            while len(members) > 1 and np.array_equal(members[-1], b[0]):
                members.pop()  # the rows past a drawn count repeat the set's first object
            gaps = [signed_distance(start, s.kind, row[: s.width], 2) for row in members]
            assert gaps == sorted(gaps)
            moved += not np.array_equal(a, b)
    assert moved > 0  # some draws were not nearest first already
    task = _targets()
    X = torch.as_tensor(_signals(task, 40, 2))
    r_drawn = robustness(task.spec(torch.as_tensor(drawn.params)), X)
    r_nearest = robustness(task.spec(torch.as_tensor(nearest.params)), X)
    torch.testing.assert_close(r_nearest, r_drawn, rtol=0, atol=0)  # a max, in any order


def test_an_unknown_row_order_is_one_line_naming_the_key():
    with pytest.raises(ConfigError) as err:
        _targets(order="farthest")
    text = str(err.value)
    assert "objects.discs.order" in text and "nearest" in text and "\n" not in text
