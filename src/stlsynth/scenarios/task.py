"""A scenario defined by data alone: a system, fixed regions, random objects, an initial-state
sampler and a specification over their names (``[scenario] name = "task"``).

.. code-block:: toml

    [scenario]
    name = "task"
    horizon = 15
    spec = "F[0,15] goal & G[0,15] !obstacles"
    system = {kind = "double_integrator", dim = 2, bound = 0.5}
    initial = {low = [0.5, 1.5, 0, 0], high = [1.5, 2.5, 0, 0]}
    regions.goal = {box = [[7, 8], [8, 9]]}

    [scenario.objects.obstacles]
    kind = "box"
    count = 1
    center = [[3.5, 4.5], [4.5, 5.5]]
    size = [[2, 2], [2, 2]]
    clear_of = ["goal"]
    obstacle = true

A predicate name in ``spec`` is a region, one object (``obstacles1``: the set's name and
the object's number) or a whole set (``obstacles``: inside any of its objects). Each object
set is one set of the environment schema
(:class:`~stlsynth.environment.Environment`).
"""

from __future__ import annotations

import itertools
import re
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import casadi
import numpy as np
import torch

from stlsynth.data import Instances
from stlsynth.environment import Environment, ObjectSet
from stlsynth.errors import ConfigError, SpecError
from stlsynth.plugins import concrete_class
from stlsynth.scenarios.base import Scenario
from stlsynth.stl import Always, And, AnyOf, Box, Circle, Formula, Not, Or, Predicate, parse
from stlsynth.stl.formula import RESERVED_NAMES
from stlsynth.systems import DoubleIntegrator, System, Unicycle, Vehicle
from stlsynth.validation import (
    FieldError,
    Table,
    at_least,
    at_most,
    between,
    box,
    check_fields,
    each,
    frozen,
    option,
    ordered,
    show,
    typed_value,
)

__all__ = ["SYSTEMS", "ObjectSampler", "Task"]

#: The systems a task names by ``system.kind`` (or ``"package.module:Class"``).
SYSTEMS: Mapping[str, type[System]] = {
    "double_integrator": DoubleIntegrator,
    "unicycle": Unicycle,
    "vehicle": Vehicle,
}

_PLACE = between(-1e6, 1e6)
_MARGIN = 1e-9  # relative rounding between a reachable position and the hull that holds it
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
_Corners = tuple[tuple[float, ...], tuple[float, ...]]
_SHAPES = ("box", "disc")
_PLURAL = {"box": "boxes", "disc": "discs", "point": "points"}


@dataclass(frozen=True)
class ObjectSampler:
    """How one set of random objects is drawn (a table ``scenario.objects.NAME``).

    Parameters
    ----------
    kind
        ``"disc"``, ``"box"`` or ``"point"``.
    count
        Objects per instance: a number (0 to 1000), or ``[min, max]`` (1 <= min <= max):
        a number drawn uniformly per instance. The set keeps ``max`` rows; those past the
        drawn number repeat the set's first object, which changes no robustness (a max or
        a min over a set is the same with an object twice).
    center
        ``[lower corner, upper corner]`` of the box the centres are drawn from, uniformly.
    radius
        ``[min, max]`` of a disc's radius.
    size
        ``[min sides, max sides]`` of a box's sides, one entry per axis.
    clear_of
        Regions and earlier object sets these objects must not touch (objects of one set
        never touch each other, unless ``overlap``).
    gap
        The distance kept from what they must not touch (>= 0).
    overlap
        Whether the objects of this set may overlap each other (stepping stones, obstacle
        fields); they still keep ``gap`` from what ``clear_of`` names.
    start_clearance
        The distance kept from the initial position (>= 0).
    obstacle
        Whether the specification forbids entering these objects: an instance where every
        position reachable at some step lies inside one of them is provably infeasible.
    """

    kind: Literal["disc", "box", "point"] = "disc"
    count: Any = 1
    center: _Corners = option(((0.0, 0.0), (1.0, 1.0)), each(each(_PLACE)))  # noqa: RUF009
    radius: tuple[float, float] = option((0.5, 0.5), each(at_least(0), at_most(1e6)), ordered())
    size: _Corners = option(((1.0, 1.0), (1.0, 1.0)), each(each(at_least(0), at_most(1e6))))  # noqa: RUF009
    clear_of: tuple[str, ...] = ()
    gap: float = option(0.0, at_least(0), at_most(1e6))
    start_clearance: float = option(0.0, at_least(0), at_most(1e6))
    obstacle: bool = False
    overlap: bool = False

    def __post_init__(self) -> None:
        check_fields(self, None)
        object.__setattr__(self, "count", _count(self.count))
        lo, hi = self.center
        if len(lo) != len(hi) or any(a > b for a, b in zip(lo, hi)):
            problem = f"must be [lower, upper] with lower <= upper, got {show(self.center)}"
            raise FieldError("center", problem)
        slo, shi = self.size
        wrong = len(slo) != len(lo) or len(shi) != len(lo) or any(a > b for a, b in zip(slo, shi))
        if self.kind == "box" and wrong:
            problem = f"must be [min, max] sides, {len(lo)} each, min <= max, got {show(self.size)}"
            raise FieldError("size", problem)

    @property
    def dim(self) -> int:
        """Dimension of the positions."""
        return len(self.center[0])

    @property
    def rows(self) -> int:
        """The set's rows of the environment parameters: its largest number of objects."""
        return self.count if isinstance(self.count, int) else self.count[1]

    def number(self, rng: np.random.Generator) -> int:
        """How many objects an instance gets (drawn from ``rng`` for a range only)."""
        if isinstance(self.count, int):
            return self.count
        return int(rng.integers(self.count[0], self.count[1] + 1))

    def draw(self, rng: np.random.Generator) -> np.ndarray:
        """One object's features: the centre, then the radius or the sides (box corners)."""
        c = np.array([rng.uniform(a, b) for a, b in zip(*self.center)])
        if self.kind == "disc":
            return np.append(c, rng.uniform(*self.radius))
        if self.kind == "box":
            half = np.array([rng.uniform(a, b) for a, b in zip(*self.size)]) / 2
            return np.concatenate([c - half, c + half])
        return c


def _count(value: Any) -> int | tuple[int, int]:
    """A ``count`` option checked: a number 0..1000 or ``[min, max]``, 1 <= min <= max."""
    if isinstance(value, int) and not isinstance(value, bool) and 0 <= value <= 1000:
        return value
    if (
        isinstance(value, tuple | list)
        and len(value) == 2
        and all(isinstance(v, int) and not isinstance(v, bool) for v in value)
        and 1 <= value[0] <= value[1] <= 1000
    ):
        return (value[0], value[1])
    problem = "must be a number 0..1000 or [min, max] with 1 <= min <= max <= 1000, got "
    raise FieldError("count", problem + show(value))


def _distance(kind_a: str, a: np.ndarray, kind_b: str, b: np.ndarray, d: int) -> float:
    """Distance between two shapes (0 when they touch or overlap; a point is a disc of
    radius 0)."""
    if kind_a == "box" and kind_b == "box":
        gap = np.maximum(np.maximum(a[:d] - b[d:], b[:d] - a[d:]), 0.0)
        return float(np.linalg.norm(gap))
    if kind_a == "box":
        return _distance(kind_b, b, kind_a, a, d)
    c, r = a[:d], (a[d] if kind_a == "disc" else 0.0)
    if kind_b == "box":
        gap = np.maximum(np.maximum(b[:d] - c, c - b[d:]), 0.0)
        return max(float(np.linalg.norm(gap)) - r, 0.0)
    rb = b[d] if kind_b == "disc" else 0.0
    return max(float(np.linalg.norm(c - b[:d])) - r - rb, 0.0)


def _touches(kind_a: str, a: np.ndarray, kind_b: str, b: np.ndarray, d: int, gap: float) -> bool:
    """Whether two shapes come within ``gap`` of each other. Two discs compare centres
    (``|c_a - c_b| <= r_a + r_b + gap``), so the test is exact at ``gap = 0``."""
    if kind_a in ("disc", "point") and kind_b in ("disc", "point"):
        ra = a[d] if kind_a == "disc" else 0.0
        rb = b[d] if kind_b == "disc" else 0.0
        return bool(np.linalg.norm(a[:d] - b[:d]) <= ra + rb + gap)
    return _distance(kind_a, a, kind_b, b, d) <= gap


def _region(name: str, table: Any, dim: int) -> tuple[str, np.ndarray]:
    """A fixed region from ``{box = [lower, upper]}`` or ``{disc = [centre..., radius]}``."""
    if not isinstance(table, Mapping) or len(table) != 1 or next(iter(table)) not in _SHAPES:
        problem = "must be {box = [lower, upper]} or {disc = [centre..., r]}, got "
        problem += show(table)
        raise FieldError(f"regions.{name}", problem)
    kind, value = next(iter(table.items()))
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise FieldError(f"regions.{name}.{kind}", f"must be numbers, got {show(value)}") from None
    want = (2, dim) if kind == "box" else (dim + 1,)
    if arr.shape != want or not np.all(np.isfinite(arr)) or np.abs(arr).max() > 1e6:
        problem = f"must be finite numbers of shape {list(want)}, got {show(value)}"
        raise FieldError(f"regions.{name}.{kind}", problem)
    if kind == "box" and np.any(arr[0] > arr[1]):
        problem = f"lower corner exceeds upper corner: {show(value)}"
        raise FieldError(f"regions.{name}.box", problem)
    if kind == "disc" and arr[-1] < 0:
        raise FieldError(f"regions.{name}.disc", f"radius must be >= 0, got {show(value)}")
    return kind, arr.reshape(-1)


def _system(table: Any) -> System:
    """The system a ``system`` table names by ``kind``, built from its other keys; the system
    a string names, built with its defaults; or the system itself."""
    if isinstance(table, System):
        return table
    where = "system" if isinstance(table, str) else "system.kind"
    if isinstance(table, str):  # system = "kind" is system = {kind = "kind"}
        table = {"kind": table}
    if not isinstance(table, Mapping):
        problem = f"must be a table {{kind = ...}}, a system's name or a System, got {show(table)}"
        raise FieldError("system", problem)
    options = dict(table)
    kind = options.pop("kind", None)
    known = f"{', '.join(SYSTEMS)}; or 'package.module:Class'"
    if not isinstance(kind, str):
        raise FieldError(where, f"must name a system ({known}), got {show(kind)}")
    if kind in SYSTEMS:
        cls = SYSTEMS[kind]
    elif ":" in kind:
        try:
            cls = concrete_class(kind, System)
        except ValueError as exc:
            raise FieldError(where, str(exc), colon=True) from None
    else:
        raise FieldError(where, f"unknown system {kind!r} (known: {known})", colon=True)
    hints = typing.get_type_hints(cls)
    options = {
        k: typed_value(frozen(v), hints[k], f"system.{k}") if k in hints else v
        for k, v in options.items()
    }
    try:
        return cls(**options)
    except TypeError as exc:
        raise FieldError("system", f"{kind}: {exc}", colon=True) from None
    except (ValueError, ConfigError) as exc:
        raise FieldError("system", str(exc), colon=True) from None


def _signed_distance(point: np.ndarray, kind: str, obj: np.ndarray, d: int) -> float:
    """Signed distance from a point to a shape (negative inside)."""
    if kind == "box":
        excess = np.maximum(obj[:d] - point, point - obj[d:])
        outside = float(np.linalg.norm(np.maximum(excess, 0.0)))
        return outside + min(float(excess.max()), 0.0)
    r = obj[d] if kind == "disc" else 0.0
    return float(np.linalg.norm(point - obj[:d])) - r


def _inside(points: np.ndarray, kind: str, obj: np.ndarray, d: int, margin: float = 0.0) -> bool:
    """Whether every point (V, d) lies strictly inside a shape grown by ``margin`` (so does
    their hull)."""
    if kind == "box":
        return bool(((points > obj[:d] - margin) & (points < obj[d:] + margin)).all())
    if kind == "disc":
        return bool(np.linalg.norm(points - obj[:d], axis=-1).max() < obj[d] + margin)
    return False


def _rows(p: Any, row: int, cols: slice | int) -> Any:
    """Columns ``cols`` of object ``row`` of parameters (B, N, W), (N, W) or CasADi (N, W)."""
    if isinstance(p, (casadi.SX, casadi.MX, casadi.DM)):
        return p[row, cols].T
    if p.ndim == 3:
        return p[:, row, cols]
    if p.ndim == 2:
        return p[row, cols]
    raise ConfigError(
        f"params must have shape (B, N_rows, width) or (N_rows, width), got {tuple(p.shape)}"
    )


def _forbidden_windows(formula: Formula) -> dict[str, list[tuple[int, int]]]:
    """The steps at which the specification forbids each named predicate: the windows
    ``[a, b]`` of its top-level conjuncts ``G[a,b] !P`` (``P`` a predicate, an
    :class:`~stlsynth.stl.AnyOf` of predicates, or a disjunction of them), by name of
    each predicate so forbidden. Entering one in its window violates the specification."""
    conjuncts = formula.args if isinstance(formula, And) else (formula,)
    windows: dict[str, list[tuple[int, int]]] = {}
    for c in conjuncts:
        if not (isinstance(c, Always) and isinstance(c.arg, Not)):
            continue
        inner = c.arg.arg
        parts = inner.args if isinstance(inner, Or) else (inner,)
        names: list[str] = []
        for part in parts:
            leaves = part.members if isinstance(part, AnyOf) else (part,)
            if not all(isinstance(p, Predicate) and p.name for p in leaves):
                names = []
                break
            names += [str(p.name) for p in leaves]
        end = c.interval.end if c.interval.end is not None else 10**9
        for name in names:
            windows.setdefault(name, []).append((c.interval.start, end))
    return windows


@dataclass(frozen=True)
class Task(Scenario):
    """A task defined by data (see the module docstring for a whole example).

    Parameters
    ----------
    specification
        The specification in stlsynth's STL syntax over the names of the regions, the
        objects (``NAME1``, ``NAME2``, ...) and the object sets (``NAME``: inside any of
        its objects); its horizon must not exceed ``horizon``.
    system
        ``{kind = ..., ...}``: ``"double_integrator"`` (``dim``, ``bound``), ``"unicycle"``
        (``dt``, ``u_min``, ``u_max``), ``"vehicle"`` (``mass``, ``inertia``, ``u_min``,
        ``u_max``) or ``"package.module:Class"`` (a :class:`~stlsynth.systems.System`
        dataclass); the other keys are its options. The name alone (``system =
        "package.module:Class"``) is the system with its default options.
    horizon
        ``T``, control steps (1 to 10 000).
    gamma
        Weight of the control cost (>= 0).
    control_weights
        ``R`` of ``g(u) = sqrt(u^T diag(R) u)``, one entry > 0 per control; empty: all 1.
    initial
        ``{low = [...], high = [...]}``: the initial state is uniform in this box, one
        entry per state component (components with equal bounds are set, not drawn).
    regions
        Fixed regions by name: ``{box = [lower, upper]}`` or ``{disc = [centre..., r]}``.
    objects
        Random object sets by name, in drawing order: tables of
        :class:`ObjectSampler` options.
    reject_infeasible
        Redraw the instances that an obstacle set proves infeasible (every reachable
        position at some step inside one obstacle; only for systems that bound their
        reachable positions).
    max_tries
        Rejection-sampling draws allowed per instance: initial states, and objects over
        all of them together.
    workspace
        The box the plots show, ``[[x_min, y_min], [x_max, y_max]]``.
    distance_to
        A region whose centre gives an extra reported metric, the summed distance of the
        positions to it (as the paper's distance cost); empty: none.
    guide
        Waypoint choices for the solvers' initial guesses: a list of stages, each a list of
        region or set names (a set stands for each of its objects); one guess per
        combination visits one centre per stage, in order. Empty: zero control only.
    """

    specification: str = ""
    system: Any = Table({"kind": "double_integrator"})
    horizon: int = option(25, at_least(1), at_most(10_000))
    gamma: float = option(0.01, at_least(0), at_most(1e3))
    control_weights: tuple[float, ...] = option((), each(at_least(1e-12), at_most(1e6)))
    initial: Table = Table()
    regions: Table = Table()
    objects: Table = Table()
    reject_infeasible: bool = True
    max_tries: int = option(10_000, at_least(1), at_most(1_000_000))
    workspace: tuple[tuple[float, float], tuple[float, float]] = option(
        ((0.0, 0.0), (10.0, 10.0)), box(), each(each(_PLACE))
    )
    distance_to: str = ""
    guide: tuple[tuple[str, ...], ...] = ()

    name: ClassVar[str] = "task"

    def __post_init__(self) -> None:
        check_fields(self, None)
        system = _system(self.system)
        object.__setattr__(self, "system", system)
        d = len(system.position_dims)
        object.__setattr__(self, "_bounds", self._initial_box(system.n_x))
        regions = {name: _region(name, table, d) for name, table in self.regions.items()}
        object.__setattr__(self, "_regions", regions)
        object.__setattr__(self, "_samplers", self._object_samplers(d))
        self._check_names()
        if self.control_weights and len(self.control_weights) != system.n_u:
            problem = f"must have {system.n_u} entries (one per control), got "
            raise FieldError("control_weights", problem + show(self.control_weights))
        if self.distance_to and self.distance_to not in regions:
            known = ", ".join(regions) or "none defined"
            problem = f"must name a region ({known}), got {self.distance_to!r}"
            raise FieldError("distance_to", problem)
        for i, stage in enumerate(self.guide):
            for name in stage:
                if name not in regions and name not in self._samplers:
                    problem = f"names neither a region nor an object set: {name!r}"
                    raise FieldError(f"guide[{i}]", problem)
                if name in self._samplers and not self._samplers[name].rows:
                    problem = f"names the object set {name!r}, which has no objects"
                    raise FieldError(f"guide[{i}]", problem)
        self._check_specification()

    # ------------------------------------------------------------------ construction

    def _initial_box(self, n_x: int) -> tuple[np.ndarray, np.ndarray]:
        unknown = sorted(set(self.initial) - {"low", "high"})
        if unknown:
            raise FieldError(f"initial.{unknown[0]}", "unknown key (known: high, low)")
        out = []
        for key in ("low", "high"):
            value = self.initial.get(key, (0.0,) * n_x)
            try:
                arr = np.asarray(value, dtype=float)
            except (TypeError, ValueError):
                raise FieldError(f"initial.{key}", f"must be numbers, got {show(value)}") from None
            if arr.shape != (n_x,) or not np.all(np.isfinite(arr)) or np.abs(arr).max() > 1e6:
                problem = f"must be {n_x} finite numbers (one per state component), got "
                raise FieldError(f"initial.{key}", problem + show(value))
            out.append(arr)
        if np.any(out[0] > out[1]):
            problem = f"low {show(out[0].tolist())} exceeds high in some entry"
            raise FieldError("initial", problem, colon=True)
        return out[0], out[1]

    def _object_samplers(self, d: int) -> dict[str, ObjectSampler]:
        samplers: dict[str, ObjectSampler] = {}
        for name, table in self.objects.items():
            where = f"objects.{name}"
            if not isinstance(table, Mapping):
                raise FieldError(where, f"must be a table of sampler options, got {show(table)}")
            options = {k: frozen(v) for k, v in table.items()}
            try:
                sampler = ObjectSampler(**options)
            except FieldError as exc:
                raise FieldError(f"{where}.{exc.key}", exc.problem, colon=exc.colon) from None
            except TypeError as exc:
                known = ", ".join(ObjectSampler.__dataclass_fields__)
                raise FieldError(where, f"{exc} (known: {known})", colon=True) from None
            if sampler.dim != d:
                problem = f"must have {d} coordinates per corner (the system's position), got "
                raise FieldError(f"{where}.center", problem + show(sampler.center))
            for other in sampler.clear_of:
                if other not in self._regions and other not in samplers:
                    problem = f"names neither a region nor an earlier object set: {other!r}"
                    raise FieldError(f"{where}.clear_of", problem)
            samplers[name] = sampler
        return samplers

    def _check_names(self) -> None:
        names = list(self._regions) + list(self._samplers)
        members = [f"{n}{i + 1}" for n, s in self._samplers.items() for i in range(s.rows)]
        for name in names:
            if not _NAME.match(name) or name in RESERVED_NAMES:
                where = "regions" if name in self._regions else "objects"
                reserved = ", ".join(sorted(RESERVED_NAMES))
                problem = (
                    f"name {name!r} is not a predicate name (letters, digits, _; not {reserved})"
                )
                raise FieldError(where, problem, colon=True)
        seen: set[str] = set()
        for name in names + members:
            if name in seen:
                problem = f"the name {name!r} is used twice (regions, sets, their objects)"
                raise FieldError("objects", problem, colon=True)
            seen.add(name)

    def _check_specification(self) -> None:
        if not self.specification.strip():
            problem = "must be a formula over the regions and objects, got an empty text"
            raise FieldError("specification", problem)
        try:
            formula = self.spec(np.zeros(self.params_shape()) + self._placeholder_row())
        except SpecError as exc:
            unusable = [n for n, s in self._samplers.items() if s.kind == "point" or not s.rows]
            hint = f" (points and empty sets are no regions: {', '.join(unusable)})" * bool(
                unusable
            )
            raise FieldError("specification", f"{exc}{hint}", colon=True) from None
        if formula.horizon is None or formula.horizon > self.horizon:
            steps = formula.horizon or "an unbounded number of"
            problem = f"needs {steps} steps, more than the horizon {self.horizon}"
            raise FieldError("specification", problem, colon=True)
        windows = _forbidden_windows(formula)
        object.__setattr__(self, "_windows", windows)
        for name, sampler in self._samplers.items():
            members = [f"{name}{i + 1}" for i in range(sampler.rows)]
            if sampler.obstacle and not all(m in windows for m in members):
                problem = (
                    f"is true but the specification has no top-level G[a,b] !{name} (or "
                    f"G[a,b] !{name}1 ...): nothing forbids entering these objects"
                )
                raise FieldError(f"objects.{name}.obstacle", problem)

    def _placeholder_row(self) -> np.ndarray:
        """A valid row for every kind (corners 0 and 1, radius 1), to check the text."""
        d = len(self.system.position_dims)
        row = np.zeros(self.params_shape()[1])
        row[d : 2 * d] = 1.0
        return row

    # --------------------------------------------------------------------- interface

    def environment(self) -> Environment:
        """One set per entry of ``objects``, in order."""
        d = len(self.system.position_dims)
        sets = tuple(ObjectSet(n, s.kind, s.rows, d) for n, s in self._samplers.items())
        return Environment(sets)

    def params_shape(self) -> tuple[int, int]:
        """``(objects, widest kind)`` (width at least 1)."""
        env = self.environment()
        return env.n_rows, max(env.width, 1)

    def spec_text(self) -> str:
        """The specification as written."""
        return self.specification

    def predicates(self, params: Any) -> dict[str, Any]:
        """Every named predicate for parameters ``params`` ((B, N, W), (N, W) or CasADi):
        the regions, each disc or box object (``NAME1``, ...) and each set of them
        (``NAME``, :class:`~stlsynth.stl.AnyOf` its objects). Points are no predicates."""
        dims = self.system.position_dims
        d = len(dims)
        preds: dict[str, Any] = {}
        for name, (kind, arr) in self._regions.items():
            if kind == "box":
                preds[name] = Box(arr[:d], arr[d:], dims)
            else:
                preds[name] = Circle(arr[:d], arr[d], dims)
        row = 0
        for name, s in self._samplers.items():
            for i in range(s.rows):
                if s.kind == "disc":
                    c, r = _rows(params, row, slice(0, d)), _rows(params, row, d)
                    preds[f"{name}{i + 1}"] = Circle(c, r, dims, name=f"{name}{i + 1}")
                elif s.kind == "box":
                    lo, hi = _rows(params, row, slice(0, d)), _rows(params, row, slice(d, 2 * d))
                    preds[f"{name}{i + 1}"] = Box(lo, hi, dims, name=f"{name}{i + 1}")
                row += 1
            members = [preds[f"{name}{i + 1}"] for i in range(s.rows) if s.kind != "point"]
            if members:
                preds[name] = AnyOf(tuple(members))
        return preds

    def spec(self, params: Any) -> Formula:
        """The specification for environment parameters ``params``."""
        return parse(self.specification, predicates=self.predicates(params))

    # ---------------------------------------------------------------------- sampling

    def sample(self, n: int, rng: np.random.Generator) -> Instances:
        """Draw ``n`` instances by rejection sampling.

        Per instance: the initial state, then each object set in order, each object until
        it keeps its gaps (from its own set, from what ``clear_of`` names, from the initial
        position); then, with ``reject_infeasible``, a proven-infeasible draw starts over.

        Raises
        ------
        ConfigError
            When ``n <= 0`` or the objects cannot be placed within ``max_tries`` draws
            (naming the set).
        """
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n <= 0:
            raise ConfigError(f"n must be an integer > 0, got {n!r}")
        x0 = np.empty((n, self.system.n_x))
        params = np.zeros((n, *self.params_shape()))
        for i in range(n):
            x0[i], params[i] = self._sample_one(rng)
        return Instances(x0, params, np.arange(n, dtype=np.int64))

    def _sample_one(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        low, high = self._bounds  # type: ignore[attr-defined]
        drawn = [j for j in range(len(low)) if low[j] < high[j]]
        budget = [self.max_tries]  # object draws, over every attempt of this instance
        for _ in range(self.max_tries):
            x = low.copy()
            for j in drawn:
                x[j] = rng.uniform(low[j], high[j])
            placed: dict[str, list[np.ndarray]] = {}
            for name, sampler in self._samplers.items():
                placed[name] = self._place(name, sampler, x, placed, rng, budget)
            rows = self._pack(placed)
            if self.reject_infeasible and self._trapped(x, rows):
                continue
            return x, rows
        raise ConfigError(
            f"scenario: could not draw an instance within max_tries={self.max_tries} "
            "initial states (every draw proven infeasible)"
        )

    def _place(
        self,
        name: str,
        sampler: ObjectSampler,
        x: np.ndarray,
        placed: dict[str, list[np.ndarray]],
        rng: np.random.Generator,
        budget: list[int],
    ) -> list[np.ndarray]:
        """The objects of one set for the initial state ``x``, drawn from the budget."""
        d = sampler.dim
        start = x[list(self.system.position_dims)]
        members: list[np.ndarray] = []
        wanted = sampler.number(rng)
        while len(members) < wanted and budget[0] > 0:
            budget[0] -= 1
            obj = sampler.draw(rng)
            if sampler.kind == "box":
                too_close = _signed_distance(start, "box", obj, d) < sampler.start_clearance
            else:
                r = obj[d] if sampler.kind == "disc" else 0.0
                too_close = np.linalg.norm(start - obj[:d]) < r + sampler.start_clearance
            if too_close or self._blocked(sampler, obj, members, placed):
                continue
            members.append(obj)
        if len(members) < wanted:
            raise ConfigError(
                f"scenario.objects.{name}: could not place {wanted} {_PLURAL[sampler.kind]} "
                f"within max_tries={self.max_tries} draws (keeping their gaps from each other, "
                f"{', '.join(sampler.clear_of) or 'nothing else'} and the initial position)"
            )
        return members + members[:1] * (sampler.rows - wanted)

    def _blocked(
        self,
        sampler: ObjectSampler,
        obj: np.ndarray,
        members: list[np.ndarray],
        placed: dict[str, list[np.ndarray]],
    ) -> bool:
        """Whether ``obj`` comes within the gap of its set or of what ``clear_of`` names."""
        d, gap, kind = sampler.dim, sampler.gap, sampler.kind
        for other in sampler.clear_of:
            if other in self._regions:
                rkind, arr = self._regions[other]
                if _touches(kind, obj, rkind, arr, d, gap):
                    return True
            else:
                okind = self._samplers[other].kind
                if any(_touches(kind, obj, okind, m, d, gap) for m in placed[other]):
                    return True
        if sampler.overlap:
            return False
        return any(_touches(kind, obj, kind, m, d, gap) for m in members)

    def _pack(self, placed: dict[str, list[np.ndarray]]) -> np.ndarray:
        """The parameter rows (N_rows, width) of every set's objects, in order."""
        rows = np.zeros(self.params_shape())
        r = 0
        for members in placed.values():
            for m in members:
                rows[r, : len(m)] = m
                r += 1
        return rows

    def _trapped(self, x0: np.ndarray, rows: np.ndarray) -> bool:
        """Whether, at some step the specification forbids an obstacle, every position the
        system can reach lies inside it."""
        env, windows = self.environment(), self._windows  # type: ignore[attr-defined]
        obstacles = [(n, s, env.rows(n)) for n, s in self._samplers.items() if s.obstacle]
        if not obstacles or type(self.system).position_hulls is System.position_hulls:
            return False  # nothing to trap in, or no bound on the reachable positions
        steps = min(8, self.horizon)
        path = self.system.constant_control_positions(x0, steps)
        margin = _MARGIN * (1 + np.abs(x0).max()) * (1 + steps) ** 2
        # The obstacles forbidden at step k that hold the reachable path[k - 1] (with a
        # margin for rounding): only they can hold the whole hull, which costs far more.
        suspects = {
            k: [
                (sampler, obj)
                for name, sampler, rws in obstacles
                for i, obj in enumerate(rows[rws])
                if any(a <= k <= b for a, b in windows[f"{name}{i + 1}"])
                and _inside(path[k - 1 : k], sampler.kind, obj, sampler.dim, margin)
            ]
            for k in range(1, steps + 1)
        }
        if not any(suspects.values()):
            return False
        for k, points in enumerate(self.system.position_hulls(x0, steps), 1):
            if any(_inside(points, s.kind, obj, s.dim) for s, obj in suspects[k]):
                return True
        return False

    def proven_infeasible(self, x0: np.ndarray, params: np.ndarray) -> np.ndarray | None:
        """Instances where an obstacle set covers every reachable position at some step
        (``None`` without obstacle sets, or for a system that bounds no reachable
        positions: nothing to prove)."""
        if not any(s.obstacle for s in self._samplers.values()):
            return None
        x0, params = np.asarray(x0, float), np.asarray(params, float)
        if len(x0) and not self.system.position_hulls(x0[0], 1):
            return None  # the system bounds no reachable positions: nothing to prove
        return np.array([self._trapped(x, p) for x, p in zip(x0, params)], dtype=bool)

    # --------------------------------------------------------------------------- costs

    def _weights(self) -> tuple[float, ...]:
        return self.control_weights or (1.0,) * self.system.n_u

    def stage_cost(self, u: torch.Tensor, eps: float = 0.0) -> torch.Tensor:
        """``sqrt(u^T diag(R) u + eps)``: controls (..., n_u) -> (...)."""
        r = torch.tensor(self._weights(), dtype=u.dtype, device=u.device)
        return torch.sqrt((u * u * r).sum(-1) + eps)

    def stage_cost_casadi(self, u: Any, eps: float) -> Any:
        """``sqrt(u^T diag(R) u + eps)`` of a CasADi column (n_u, 1)."""
        return casadi.sqrt(sum(w * u[i] ** 2 for i, w in enumerate(self._weights())) + eps)

    def distance_cost(self, X: torch.Tensor) -> torch.Tensor:
        """``sum_k ||p_{k+1} - centre(distance_to)||`` (N,), or NaN without ``distance_to``."""
        if not self.distance_to:
            return super().distance_cost(X)
        kind, arr = self._regions[self.distance_to]
        d = len(self.system.position_dims)
        centre = (arr[:d] + arr[d:]) / 2 if kind == "box" else arr[:d]
        goal = torch.as_tensor(centre, dtype=X.dtype)
        return (X[:, 1:, list(self.system.position_dims)] - goal).norm(dim=-1).sum(-1)

    # ------------------------------------------------------------------ initial guesses

    def _centres(self, name: str, params: np.ndarray) -> list[tuple[str, np.ndarray]]:
        """The centres (B, d) that a guide name stands for: a region's, or each object's."""
        d = len(self.system.position_dims)
        b = len(params)
        if name in self._regions:
            kind, arr = self._regions[name]
            c = (arr[:d] + arr[d:]) / 2 if kind == "box" else arr[:d]
            return [(name, np.broadcast_to(c, (b, d)))]
        sampler, rows = self._samplers[name], self.environment().rows(name)
        out = []
        for i, r in enumerate(range(rows.start, rows.stop)):
            obj = params[:, r]
            c = (obj[:, :d] + obj[:, d : 2 * d]) / 2 if sampler.kind == "box" else obj[:, :d]
            out.append((f"{name}{i + 1}", c))
        return out

    def batch_guesses(
        self, x0: np.ndarray, params: np.ndarray
    ) -> tuple[list[str], np.ndarray, np.ndarray]:
        """One guess per combination of the ``guide`` stages: a path from the initial
        position through one centre per stage, followed by the system's tracking law
        (:meth:`~stlsynth.systems.System.track`); none without a guide or a law."""
        x0, params = np.asarray(x0, float), np.asarray(params, float)
        b, T, nu = len(x0), self.horizon, self.system.n_u
        none = [], np.zeros((b, 0, T, nu)), np.zeros((b, 0), dtype=bool)
        if not self.guide:
            return none
        names, paths = [], []
        choices = [[c for n in stage for c in self._centres(n, params)] for stage in self.guide]
        for combo in itertools.product(*choices):
            names.append("+".join(name for name, _ in combo))
            paths.append(np.stack([c for _, c in combo], 1))  # (B, W, d)
        start = x0[:, list(self.system.position_dims)]
        g = len(names)
        waypoints = np.stack(paths, 1).reshape(b * g, -1, start.shape[1])
        positions = _along(np.repeat(start, g, 0), waypoints, T)
        controls = self.system.track(np.repeat(x0, g, 0), positions)
        if controls is None:
            return none
        return names, controls.reshape(b, g, T, nu), np.ones((b, g), dtype=bool)

    def initial_guesses(self, x0: np.ndarray, params: np.ndarray) -> dict[str, np.ndarray]:
        """Zero control and the :meth:`batch_guesses` of one instance."""
        names, controls, _ = self.batch_guesses(x0[None], params[None])
        guesses = {"zero": np.zeros((self.horizon, self.system.n_u))}
        guesses.update({name: controls[0, i] for i, name in enumerate(names)})
        return guesses

    # ---------------------------------------------------------------------------- plot

    def plot(self, ax: Any, params: np.ndarray | None = None) -> Any:
        """Draw the regions (labelled), and for an instance its objects, in the workspace
        (the first two position components)."""
        colors = ["tab:green", "yellowgreen", "tab:olive", "tab:cyan", "tab:purple"]
        for i, (name, (kind, arr)) in enumerate(self._regions.items()):
            d = len(self.system.position_dims)
            _patch(ax, kind, arr, d, color=colors[i % len(colors)], alpha=0.45, label=name)
        if params is not None:
            params = np.asarray(params, float)
            for j, (name, sampler) in enumerate(self._samplers.items()):
                color = "0.45" if sampler.obstacle else f"C{j % 10}"
                for k, obj in enumerate(params[self.environment().rows(name)]):
                    label = name if k == 0 else None
                    _patch(ax, sampler.kind, obj, sampler.dim, color=color, alpha=0.6, label=label)
        (x0, y0), (x1, y1) = self.workspace
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        ax.set_aspect("equal")
        return ax


def _patch(ax: Any, kind: str, arr: np.ndarray, d: int, **style: Any) -> None:
    """One shape of dimension ``d`` on a matplotlib Axes (its first two coordinates)."""
    from matplotlib.patches import Circle as DiscPatch
    from matplotlib.patches import Rectangle

    if kind == "box":
        lo, hi = arr[:d], arr[d:]
        ax.add_patch(Rectangle((lo[0], lo[1]), hi[0] - lo[0], hi[1] - lo[1], **style))
    elif kind == "disc":
        ax.add_patch(DiscPatch((arr[0], arr[1]), arr[d], **style))
    else:
        ax.plot([arr[0]], [arr[1]], marker="x", linestyle="", **style)


def _along(start: np.ndarray, waypoints: np.ndarray, T: int) -> np.ndarray:
    """Positions (M, T+1, d) along the path from ``start`` (M, d) through ``waypoints``
    (M, W, d) at constant speed, arriving at the last waypoint at 90% of the horizon."""
    pts = np.concatenate([start[:, None], waypoints], 1)  # (M, W+1, d)
    seg = np.linalg.norm(np.diff(pts, axis=1), axis=-1)  # (M, W)
    cum = np.concatenate([np.zeros((len(pts), 1)), np.cumsum(seg, 1)], 1)
    total = np.maximum(cum[:, -1:], 1e-9)
    s = total * np.minimum(np.arange(T + 1) / max(0.9 * T, 1), 1.0)[None]  # (M, T+1)
    out = np.empty((len(pts), T + 1, pts.shape[2]))
    for m in range(len(pts)):
        for j in range(pts.shape[2]):
            out[m, :, j] = np.interp(s[m], cum[m], pts[m, :, j])
    return out
