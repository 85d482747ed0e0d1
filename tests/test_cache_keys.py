"""Cache keys derived from the configuration schema (:func:`stlsynth.config.stage_key`).

A field that determines a stage's results enters the key of that stage and of every later
one; a field that says only where or how fast work runs enters none; a later stage's field
never enters an earlier stage's key. The fields are enumerated from the dataclasses; which
stage each one belongs to, and the few that affect no result, are stated here by hand as
the specification the schema's declarations must meet.
"""

from __future__ import annotations

import dataclasses
import functools
import types
import typing
from pathlib import Path
from typing import Any, Literal, NamedTuple

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stlsynth.config import (
    ExperimentConfig,
    ScenarioConfig,
    config_from_dict,
    config_to_dict,
    load_config,
)
from stlsynth.errors import ConfigError
from stlsynth.hashing import stable_hash
from stlsynth.scenarios import SCENARIOS
from stlsynth.stages.keys import key_steps, stage_key
from stlsynth.validation import Interval, KeyRole, field_key_role, field_rules, is_inline

ROOT = Path(__file__).resolve().parents[1]

ORDER = [
    "solve_shard", "solve", "cluster", "classify", "train", "refine_round", "refine",
    "ablation", "evaluate",
]  # fmt: skip
#: The stage whose key a section's fields enter first.
SECTION_STAGE = {
    "scenario": "solve_shard", "solve": "solve_shard", "cluster": "cluster",
    "classify": "classify", "train": "train", "refine": "refine_round", "ablation": "ablation",
    "evaluate": "evaluate",
}  # fmt: skip
#: Fields that enter a later stage than their section's: the solve stage's set of ``n``
#: instances (its shards do not depend on ``n``), what the refine stage uses after its
#: rounds (a round's controllers do not depend on how many rounds follow), and the
#: mode-conditioned controller of the train stage (the other controllers do not depend on
#: whether it is trained beside them; the evaluation does).
LATER = {
    "solve.n": "solve",
    "train.conditioned": "evaluate",
    "refine.rounds": "refine",
    "refine.classifier_epochs": "refine",
    "refine.classifier_batch_size": "refine",
    "refine.label": "refine",
    "refine.keep": "refine",
}
#: Where or how fast work runs. The thread counts are not here: torch's floating-point
#: results depend on the number of threads.
NO_RESULTS = {
    "solve.executor",
    "solve.workers",
    "solve.ray_address",
    "train.workers",
    "train.executor",
    "train.ray_address",
}


#: Valid other values of string fields that take names (any text is another ray address).
OTHER_STRINGS = {"controller_class": ["stlsynth.models:RNNController"]}


class Leaf(NamedTuple):
    path: tuple[str, ...]  # the key as a configuration file nests it
    tp: Any
    field: dataclasses.Field


def _leaves() -> list[Leaf]:
    """Every key of every table, from the dataclasses (inline options in their holder's)."""
    out = [Leaf(("scenario", "name"), str, dataclasses.fields(ScenarioConfig)[0])]
    scenario = SCENARIOS[ScenarioConfig.name]
    hints = typing.get_type_hints(ExperimentConfig)
    stack = [(("scenario",), scenario)] + [((n,), hints[n]) for n in hints if n != "scenario"]
    while stack:
        path, cls = stack.pop()
        sub = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if dataclasses.is_dataclass(sub[f.name]):
                stack.append((path if is_inline(f) else (*path, f.name), sub[f.name]))
            else:
                out.append(Leaf((*path, f.name), sub[f.name], f))
    return out


LEAVES = _leaves()
BASES = {
    "default": {},
    "quick": "quick.toml",
    "paper_b64": "paper_b64.toml",
    "hybrid": {"solve": {"solver": "hybrid"}, "refine": {"enabled": True}},
    "signature": {"cluster": {"features": "signature"}},
}


@functools.cache
def _base(name: str) -> ExperimentConfig:
    spec = BASES[name]
    return load_config(ROOT / "configs" / spec) if isinstance(spec, str) else config_from_dict(spec)


def _get(data: dict, path: tuple[str, ...]) -> Any:
    for key in path[:-1]:
        data = data.get(key, {})
    return data.get(path[-1])


def _set(config: ExperimentConfig, path: tuple[str, ...], value: Any) -> ExperimentConfig:
    data = config_to_dict(config)
    table = data
    for key in path[:-1]:
        table = table.setdefault(key, {})
    table[path[-1]] = value
    return config_from_dict(data)


def _others(tp: Any, value: Any, f: dataclasses.Field | None) -> list[Any]:
    """Values of type ``tp`` other than ``value`` (some may break a rule: filtered later)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is Literal:
        return [a for a in args if a != value]
    if origin in (typing.Union, types.UnionType):
        return _others(next(a for a in args if a is not type(None)), value, f)
    if tp is bool:
        return [not value]
    if tp is int:
        upper = [r.hi for r in (field_rules(f) if f else ()) if isinstance(r, Interval)]
        fits = not upper or value + 2 <= min(upper)
        return [value + 1, value + 2] if fits else [value - 1, value - 2]
    if tp is float:
        return [v for v in (value * 1.5 if value else 0.25, value + 0.25, value / 2) if v != value]
    if tp is str:
        return [*OTHER_STRINGS.get(f.name if f else "", ()), value + "x"]
    if origin is tuple:
        entry = args[0]
        if not value:
            return [[1.0] * k for k in range(1, 7)]
        return [[first, *value[1:]] for first in _others(entry, value[0], None)]
    raise AssertionError(f"no other values for {tp}")  # pragma: no cover


def _thaw(value: Any) -> Any:
    return [_thaw(v) for v in value] if isinstance(value, tuple | list) else value


@functools.cache
def _changes(base: str, index: int) -> tuple[ExperimentConfig, ...]:
    """The configurations that differ from base ``base`` in leaf ``LEAVES[index]`` only."""
    leaf = LEAVES[index]
    config = _base(base)
    current = _get(config_to_dict(config), leaf.path)
    current = _thaw(leaf.field.default if current is None else current)
    out = []
    for value in _others(leaf.tp, current, leaf.field):
        try:
            out.append(_set(config, leaf.path, value))
        except ConfigError:
            continue
    return tuple(out)


def test_every_key_has_another_valid_value_to_try():
    """Else the property below would say nothing about it."""
    untried = {
        ".".join(leaf.path)
        for i, leaf in enumerate(LEAVES)
        if not _changes("default", i) and not _changes("hybrid", i)
    }
    # Another scenario needs options of its own (a task its specification), so the name
    # alone has no other valid value; tests/scenarios covers the other scenarios.
    assert untried <= {"scenario.name"}


def _in_use(config: ExperimentConfig, path: tuple[str, ...]) -> bool:
    """The options of a solver not in use do not count, nor those of the signature
    clustering under another feature."""
    if path in (("cluster", "min_share"), ("cluster", "signature_order")):
        return config.cluster.features == "signature"
    solver = config.solve.solver
    if path[:2] == ("solve", "ipopt"):
        return solver in ("ipopt", "hybrid")
    if path[:2] == ("solve", "batched"):
        return solver in ("batched", "hybrid")
    if path == ("solve", "polish"):
        return solver == "hybrid"
    return True


def _keys(config: ExperimentConfig) -> dict[str, str]:
    return {stage: stage_key(config, stage) for stage in ORDER}


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(sorted(BASES)), st.integers(0, len(LEAVES) - 1), st.data())
def test_a_field_changes_the_keys_of_its_stage_and_every_later_one_and_no_other(base, index, data):
    changes = _changes(base, index)
    if not changes:
        return
    changed = data.draw(st.sampled_from(changes))
    path = LEAVES[index].path
    name = ".".join(path)
    first = ORDER.index(LATER.get(name, SECTION_STAGE[path[0]]))
    counts = name not in NO_RESULTS and _in_use(_base(base), path)
    before, after = _keys(_base(base)), _keys(changed)
    for i, stage in enumerate(ORDER):
        if counts and i >= first:
            assert after[stage] != before[stage], (name, stage)
        else:
            assert after[stage] == before[stage], (name, stage)


@settings(max_examples=60, deadline=None)
@given(
    st.sampled_from(sorted(BASES)),
    st.sampled_from(["local", "ray"]),
    st.integers(0, 64),
    st.text(max_size=12),
    st.integers(0, 64),
)
def test_where_and_how_fast_work_runs_changes_no_key(base, executor, workers, address, train):
    config = _base(base)
    moved = dataclasses.replace(
        config,
        solve=dataclasses.replace(
            config.solve, executor=executor, workers=workers, ray_address=address
        ),
        train=dataclasses.replace(config.train, workers=train),
    )
    assert _keys(moved) == _keys(config)


def test_the_fields_that_affect_no_result_are_those_that_say_where_work_runs():
    marked = {".".join(x.path) for x in LEAVES if not field_key_role(x.field).affects_results}
    assert marked == NO_RESULTS
    assert "train.threads" in {".".join(x.path) for x in LEAVES} - marked
    assert "classify.threads" in {".".join(x.path) for x in LEAVES} - marked


def test_the_stages_declare_the_chain_of_keys_in_pipeline_order():
    steps = dict(key_steps())
    assert list(steps) == [*ORDER, "report"]
    for section, stage in SECTION_STAGE.items():
        assert section in steps[stage]


def _old_results_hash(config: ExperimentConfig) -> str:
    """``SolveConfig.results_hash`` as it was: the key its solved shards were written with."""
    solve = dataclasses.asdict(config.solve)
    for key in ("n", "executor", "workers", "ray_address"):
        solve.pop(key)
    solve["shard_size"] = config.solve.resolved_shard_size
    if config.solve.solver == "ipopt":
        solve.pop("batched")
    if config.solve.solver != "hybrid":
        solve.pop("polish")
    if config.solve.solver == "batched":
        solve.pop("ipopt")
    return stable_hash({"scenario": dataclasses.asdict(config.scenario), "solve": solve})


@pytest.mark.parametrize("base", sorted(BASES))
def test_solve_shard_key_is_the_earlier_results_hash_so_solved_shards_stay_valid(base):
    assert stage_key(_base(base), "solve_shard") == _old_results_hash(_base(base))


def test_shard_size_zero_keys_as_the_size_it_resolves_to():
    def key(**solve: Any) -> str:
        return stage_key(config_from_dict({"solve": solve}), "solve_shard")

    assert key(shard_size=0) == key(shard_size=10) != key(shard_size=11)
    assert key(solver="batched", shard_size=0) == key(solver="batched", shard_size=100)
    assert key(solver="batched", shard_size=0) != key(solver="batched", shard_size=10)


def test_options_of_a_solver_not_in_use_change_no_key():
    def keys(**solve: Any) -> dict[str, str]:
        return _keys(config_from_dict({"solve": solve}))

    assert keys(solver="batched", ipopt={"max_iter": 3}) == keys(solver="batched")
    assert keys(solver="ipopt", batched={"lr": 0.5}) == keys(solver="ipopt")
    assert keys(solver="ipopt", polish=5) == keys(solver="ipopt")
    assert keys(solver="hybrid", polish=5) != keys(solver="hybrid")
    assert keys(solver="hybrid", ipopt={"max_iter": 3}) != keys(solver="hybrid")
    assert keys(solver="hybrid", batched={"lr": 0.5}) != keys(solver="hybrid")


def test_more_refine_rounds_keep_the_rounds_key_and_change_the_stage_key():
    base = config_from_dict({"refine": {"enabled": True, "rounds": 2}})
    more = config_from_dict({"refine": {"enabled": True, "rounds": 5}})
    slower = config_from_dict({"refine": {"enabled": True, "rounds": 2, "lr": 0.01}})
    assert stage_key(more, "refine_round") == stage_key(base, "refine_round")
    assert stage_key(more, "refine") != stage_key(base, "refine")
    assert stage_key(slower, "refine_round") != stage_key(base, "refine_round")


def test_a_key_changes_with_the_stage_it_is_for():
    assert len(set(_keys(ExperimentConfig()).values())) == len(ORDER)


def test_stage_key_refuses_an_unknown_stage():
    with pytest.raises(ValueError, match=r"unknown stage 'nope' \(known: solve_shard, solve,"):
        stage_key(ExperimentConfig(), "nope")


def test_a_key_role_used_if_without_values_is_refused():
    with pytest.raises(ValueError, match="used_if needs a field and at least one value"):
        KeyRole(used_if=("solver",))
