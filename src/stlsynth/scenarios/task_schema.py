"""The options of a task (:class:`~stlsynth.scenarios.Task`) checked and read into a
:class:`TaskLayout`: the system, the initial box, the regions, the object sets and the
steps at which the specification forbids each name.

Every bad option is one :class:`~stlsynth.validation.FieldError` naming its key.
"""

from __future__ import annotations

import dataclasses
import re
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import casadi
import numpy as np

from stlsynth.environment import Environment, ObjectSet
from stlsynth.errors import ConfigError, SpecError
from stlsynth.plugins import concrete_class
from stlsynth.scenarios.feasibility import forbidden_windows
from stlsynth.scenarios.object_sampler import ObjectSampler
from stlsynth.stl import AnyOf, Box, Circle, parse
from stlsynth.stl.formula import RESERVED_NAMES
from stlsynth.systems import DoubleIntegrator, System, Unicycle, Vehicle
from stlsynth.validation import FieldError, frozen, show, typed_value

if TYPE_CHECKING:
    from stlsynth.scenarios.task import Task

__all__ = ["SYSTEMS", "TaskLayout", "build_system", "lay_out"]

#: The systems a task names by ``system.kind`` (or ``"package.module:Class"``).
SYSTEMS: Mapping[str, type[System]] = {
    "double_integrator": DoubleIntegrator,
    "unicycle": Unicycle,
    "vehicle": Vehicle,
}

_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
_SHAPES = ("box", "disc")


@dataclass(frozen=True, eq=False)
class TaskLayout:
    """A task's options as checked, read into arrays.

    Parameters
    ----------
    dims
        The state components that are the position (the system's ``position_dims``), d of
        them.
    low, high
        The initial box, (n_x,) each.
    regions
        ``(kind, row)`` of each fixed region by name: ``"box"`` and its corners (2d,) or
        ``"disc"`` and its centre and radius (d + 1,).
    samplers
        The object sets by name, in drawing order.
    windows
        The steps ``[a, b]`` at which the specification forbids each predicate name (see
        :func:`~stlsynth.scenarios.feasibility.forbidden_windows`).
    """

    dims: tuple[int, ...]
    low: np.ndarray
    high: np.ndarray
    regions: dict[str, tuple[str, np.ndarray]]
    samplers: dict[str, ObjectSampler]
    windows: dict[str, list[tuple[int, int]]] = field(default_factory=dict)

    def environment(self) -> Environment:
        """One set per object set, in order."""
        d = len(self.dims)
        return Environment(tuple(ObjectSet(n, s.kind, s.rows, d) for n, s in self.samplers.items()))

    def params_shape(self) -> tuple[int, int]:
        """``(objects, widest kind)`` (width at least 1)."""
        env = self.environment()
        return env.n_rows, max(env.width, 1)

    def predicates(self, params: Any) -> dict[str, Any]:
        """Every named predicate for parameters ``params`` ((B, N, W), (N, W) or CasADi):
        the regions, each disc or box object (``NAME1``, ...) and each set of them
        (``NAME``, :class:`~stlsynth.stl.AnyOf` its objects). Points are no predicates."""
        dims = self.dims
        d = len(dims)
        preds: dict[str, Any] = {}
        for name, (kind, arr) in self.regions.items():
            if kind == "box":
                preds[name] = Box(arr[:d], arr[d:], dims)
            else:
                preds[name] = Circle(arr[:d], arr[d], dims)
        row = 0
        for name, s in self.samplers.items():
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


def lay_out(task: Task) -> TaskLayout:
    """Check a task's options (its ``system`` already built, :func:`build_system`) and read
    them, in the order of its fields.

    Raises
    ------
    FieldError
        The first bad option, naming its key.
    """
    system = task.system
    d = len(system.position_dims)
    low, high = _initial_box(task.initial, system.n_x)
    regions = {name: _region(name, table, d) for name, table in task.regions.items()}
    samplers = _object_samplers(task.objects, regions, d)
    _check_names(regions, samplers)
    _check_references(task, regions, samplers)
    layout = TaskLayout(system.position_dims, low, high, regions, samplers)
    windows = _check_specification(layout, task.specification, task.horizon)
    return dataclasses.replace(layout, windows=windows)


def build_system(table: Any) -> System:
    """The system a ``system`` table names by ``kind``, built from its other keys; the system
    a string names, built with its defaults; or the system itself.

    Raises
    ------
    FieldError
        For an unknown kind or options the system refuses.
    """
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


def _initial_box(initial: Mapping[str, Any], n_x: int) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)``, (n_x,) each, of the ``initial`` table."""
    unknown = sorted(set(initial) - {"low", "high"})
    if unknown:
        raise FieldError(f"initial.{unknown[0]}", "unknown key (known: high, low)")
    out = []
    for key in ("low", "high"):
        value = initial.get(key, (0.0,) * n_x)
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


def _object_samplers(
    objects: Mapping[str, Any], regions: Mapping[str, Any], d: int
) -> dict[str, ObjectSampler]:
    """The object sets of the ``objects`` table, in order (each ``clear_of`` naming a region
    or an earlier set)."""
    samplers: dict[str, ObjectSampler] = {}
    for name, table in objects.items():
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
            if other not in regions and other not in samplers:
                problem = f"names neither a region nor an earlier object set: {other!r}"
                raise FieldError(f"{where}.clear_of", problem)
        samplers[name] = sampler
    return samplers


def _check_names(regions: Mapping[str, Any], samplers: Mapping[str, ObjectSampler]) -> None:
    """Every region and set a predicate name, and no name (or object's name) used twice."""
    names = list(regions) + list(samplers)
    members = [f"{n}{i + 1}" for n, s in samplers.items() for i in range(s.rows)]
    for name in names:
        if not _NAME.match(name) or name in RESERVED_NAMES:
            where = "regions" if name in regions else "objects"
            reserved = ", ".join(sorted(RESERVED_NAMES))
            problem = f"name {name!r} is not a predicate name (letters, digits, _; not {reserved})"
            raise FieldError(where, problem, colon=True)
    seen: set[str] = set()
    for name in names + members:
        if name in seen:
            problem = f"the name {name!r} is used twice (regions, sets, their objects)"
            raise FieldError("objects", problem, colon=True)
        seen.add(name)


def _check_references(
    task: Task, regions: Mapping[str, Any], samplers: Mapping[str, ObjectSampler]
) -> None:
    """``control_weights`` one per control, ``distance_to`` a region, ``guide`` regions and
    sets with objects."""
    n_u = task.system.n_u
    if task.control_weights and len(task.control_weights) != n_u:
        problem = f"must have {n_u} entries (one per control), got "
        raise FieldError("control_weights", problem + show(task.control_weights))
    if task.distance_to and task.distance_to not in regions:
        known = ", ".join(regions) or "none defined"
        problem = f"must name a region ({known}), got {task.distance_to!r}"
        raise FieldError("distance_to", problem)
    for i, stage in enumerate(task.guide):
        for name in stage:
            if name not in regions and name not in samplers:
                problem = f"names neither a region nor an object set: {name!r}"
                raise FieldError(f"guide[{i}]", problem)
            if name in samplers and not samplers[name].rows:
                problem = f"names the object set {name!r}, which has no objects"
                raise FieldError(f"guide[{i}]", problem)


def _check_specification(
    layout: TaskLayout, specification: str, horizon: int
) -> dict[str, list[tuple[int, int]]]:
    """The windows at which ``specification`` forbids each name, once it is checked: it
    parses over the layout's names, needs at most ``horizon`` steps, and forbids every
    object of each obstacle set."""
    if not specification.strip():
        problem = "must be a formula over the regions and objects, got an empty text"
        raise FieldError("specification", problem)
    try:
        placeholder = np.zeros(layout.params_shape()) + _placeholder_row(layout)
        formula = parse(specification, predicates=layout.predicates(placeholder))
    except SpecError as exc:
        unusable = [n for n, s in layout.samplers.items() if s.kind == "point" or not s.rows]
        hint = f" (points and empty sets are no regions: {', '.join(unusable)})" * bool(unusable)
        raise FieldError("specification", f"{exc}{hint}", colon=True) from None
    if formula.horizon is None or formula.horizon > horizon:
        steps = formula.horizon or "an unbounded number of"
        problem = f"needs {steps} steps, more than the horizon {horizon}"
        raise FieldError("specification", problem, colon=True)
    windows = forbidden_windows(formula)
    for name, sampler in layout.samplers.items():
        members = [f"{name}{i + 1}" for i in range(sampler.rows)]
        if sampler.obstacle and not all(m in windows for m in members):
            problem = (
                f"is true but the specification has no top-level G[a,b] !{name} (or "
                f"G[a,b] !{name}1 ...): nothing forbids entering these objects"
            )
            raise FieldError(f"objects.{name}.obstacle", problem)
    return windows


def _placeholder_row(layout: TaskLayout) -> np.ndarray:
    """A valid row for every kind (corners 0 and 1, radius 1), to check the text."""
    d = len(layout.dims)
    row = np.zeros(layout.params_shape()[1])
    row[d : 2 * d] = 1.0
    return row
