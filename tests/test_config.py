"""Configuration: validation that names the key, TOML round trip, and the declared ranges of
every field of every section (enumerated from the dataclasses)."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import math
import pickle
import re
import tempfile
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, Literal

import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from stlsynth.cli import main
from stlsynth.config import (
    ExperimentConfig,
    ScenarioConfig,
    config_from_dict,
    dump_config,
    table_keys,
    with_overrides,
)
from stlsynth.errors import ConfigError
from stlsynth.experiment import check_config, load_experiment
from stlsynth.options import (
    BatchedOptions,
    ClassifierOptions,
    ControllerOptions,
    ImitationOptions,
    IpoptOptions,
)
from stlsynth.scenarios import SCENARIOS, ReachViaTransit, build_scenario
from stlsynth.validation import (
    MAX_SEED,
    Box,
    Each,
    Interval,
    NonEmpty,
    Ordered,
    at_least,
    between,
    field_rules,
    is_inline,
    nested,
    positive,
)

ROOT = Path(__file__).resolve().parents[1]


def checked_config(data: dict[str, Any]) -> ExperimentConfig:
    """``data`` as the command line reads it: the schema (:func:`config_from_dict`), then
    the experiment against its scenario and this machine (:func:`check_config`)."""
    return check_config(config_from_dict(data))


def test_defaults_round_trip_through_toml(tmp_path):
    cfg = checked_config(
        {"scenario": {"horizon": 20, "goal": [[6, 14], [10, 16]]}, "refine": {"enabled": True}}
    )
    path = tmp_path / "c.toml"
    path.write_text(dump_config(cfg))
    assert load_experiment(path) == cfg
    assert checked_config({}) == ExperimentConfig()
    assert build_scenario(cfg.scenario).horizon == 20


@pytest.mark.parametrize(
    ("data", "match"),
    [
        ({"solve": {"n": "many"}}, r"solve\.n must be an integer"),
        ({"solve": {"n": 0}}, r"^solve\.n must be >= 1, got 0$"),
        ({"solve": {"colour": 1}}, r"solve\.colour: unknown key"),
        ({"solve": {"solver": "newton"}}, r"solve\.solver must be ipopt, batched or hybrid"),
        ({"solve": {"ipopt": {"max_iter": 0}}}, r"^solve\.ipopt\.max_iter must be >= 1, got 0$"),
        ({"solve": {"ipopt": {"tol": "small"}}}, r"solve\.ipopt\.tol must be a number"),
        ({"solve": {"batched": {"dtype": "float16"}}}, r"solve\.batched\.dtype"),
        ({"solve": {"executor": "slurm"}}, r"solve\.executor"),
        ({"scenario": {"horizon": 0}}, r"^scenario\.horizon must be >= 1, got 0$"),
        ({"scenario": {"name": "maze"}}, r"scenario\.name: unknown scenario"),
        ({"scenario": {"wind": 3}}, r"^scenario\.wind: unknown key \(known: R, clearance,"),
        ({"scenario": {"R": "ten"}}, r"^scenario"),
        ({"training": {}}, r"training: unknown section"),
        ({"refine": {"rounds": -1}}, r"refine\.rounds must be >= 0"),
        ({"refine": {"enabled": "yes"}}, r"refine\.enabled must be true or false"),
        ({"refine": {"classifier_epochs": 0}}, r"refine\.classifier_epochs must be >= 1"),
        ({"refine": {"label": "cheapest"}}, r"refine\.label must be objective or robustness"),
        ({"refine": {"keep": "first"}}, r"refine\.keep must be best or last"),
        ({"evaluate": {"simulate_rule": "x"}}, r"evaluate\.simulate_rule must be objective"),
        ({"train": {"warmup_epochs": 99}}, r"train\.warmup_epochs must be in \[0, epochs\]"),
        ({"train": {"workers": -2}}, r"train\.workers must be >= 0"),
        ({"train": {"adam_beta2": 1.0}}, r"^train\.adam_beta2 must be in \[0, 1\), got 1\.0"),
        ({"train": {"rollback": 1.0}}, r"^train\.rollback must be in \[0, 1\), got 1\.0"),
        (
            {"classify": {"keep_epoch": "best", "val_fraction": 0}},
            r'^classify\.keep_epoch must be "last" without a held-out split \(val_fraction = 0\)',
        ),
        ({"train": {"cell": "transformer"}}, r"train\.cell must be lstm, gru or rnn"),
        ({"train": {"pooling": "max"}}, r"^train\.pooling must be sum or rows, got"),
        ({"classify": {"pooling": "max"}}, r"^classify\.pooling must be sum or rows, got"),
        ({"train": {"compile": "yes"}}, r"^train\.compile must be true or false, or auto, got "),
        ({"evaluate": {"n_test": 0}}, r"evaluate\.n_test must be >= 1"),
        ({"cluster": {"criterion": "gap"}}, r"cluster\.criterion must be bic, aic, mic or"),
        ({"cluster": {"weights": [1, "a"]}}, r"cluster\.weights\[1\] must be a number"),
        ({"cluster": {"k_init": 5, "kmax": 3}}, r"cluster\.k_init must be <= kmax \(3\), got 5"),
    ],
)
def test_bad_values_name_the_key(data, match):
    with pytest.raises(ConfigError, match=match):
        checked_config(data)


@pytest.mark.parametrize("section", ["train", "classify"])
def test_reading_rows_in_order_is_refused_where_a_set_has_no_fixed_number(monkeypatch, section):
    import stlsynth.experiment
    from stlsynth.environment import Environment
    from stlsynth.scenarios import build_scenario

    class Unsized:  # the paper's scenario, its discs of no fixed number
        def __init__(self, scenario):
            self.scenario = scenario

        def __getattr__(self, name):
            return getattr(self.scenario, name)

        def environment(self):
            return Environment.of_width(3)

    monkeypatch.setattr(stlsynth.experiment, "build_scenario", lambda c: Unsized(build_scenario(c)))
    checked_config({section: {"pooling": "sum"}})
    problem = rf"^{section}\.pooling is \"rows\", but the object set 'obstacles' of the scenario"
    with pytest.raises(ConfigError, match=problem):
        checked_config({section: {"pooling": "rows"}})


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_experiment(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[solve\nn = 3")
    with pytest.raises(ConfigError, match=r"bad\.toml"):
        load_experiment(bad)


def test_every_shipped_config_loads_and_the_unfiltered_ones_change_one_key():
    root = ROOT / "configs"
    configs = {p.stem: load_experiment(p) for p in sorted(root.glob("*.toml"))}
    assert {"quick", "paper", "paper_b64"} <= set(configs)
    for name, cfg in configs.items():
        build_scenario(cfg.scenario)
        # The shipped experiments state the sampler they use rather than rely on its default.
        assert isinstance(dict(cfg.scenario.options).get("reject_infeasible"), bool), name
        if name.endswith("_unfiltered"):
            base = configs[name.removesuffix("_unfiltered")]
            options, base_options = dict(cfg.scenario.options), dict(base.scenario.options)
            assert options.pop("reject_infeasible") is False
            assert base_options.pop("reject_infeasible") is True
            assert options == base_options
            assert dataclasses.replace(cfg, scenario=base.scenario) == base


# The [train] keys of every shipped file as the flat TrainConfig read them before it nested
# ControllerOptions: the controller options they meant, written out by hand.
SHIPPED_CONTROLLERS = {
    "quick": ControllerOptions(
        epochs=45, batch_size=64, lr=0.003, lr_schedule="cosine", hidden=64, compile="auto"
    ),
    "paper": ControllerOptions(epochs=30, batch_size=8, lr=0.01, hidden=32),
    "paper_b64": ControllerOptions(
        epochs=30, batch_size=64, lr=0.003, lr_schedule="cosine", hidden=32
    ),
    "paper_fast": ControllerOptions(
        epochs=30,
        batch_size=64,
        lr=0.003,
        lr_schedule="cosine",
        hidden=32,
        compile=True,
        adam_beta2=0.99,
        rollback=0.1,
        keep_epoch="best",
    ),
} | {
    name: ControllerOptions(epochs=20, batch_size=64, lr=0.003, lr_schedule="cosine", hidden=64)
    for name in (
        "stlpy_reach_avoid",
        "stlpy_either_or",
        "stlpy_narrow_passage",
        "stlpy_random_multitarget",
        "stlpy_nonlinear_reach_avoid",
        "hard_reach_avoid",
        "hard_either_or",
    )
}
SHIPPED_CONTROLLERS["random_multitarget_long"] = dataclasses.replace(
    SHIPPED_CONTROLLERS["stlpy_random_multitarget"],
    epochs=100,
    pooling="rows",
    imitation=ImitationOptions(weight=1.0, anneal_epochs=30, pretrain_passes=100),
)
SHIPPED_N_TRAIN = (
    {"quick": 8000, "paper": 48000, "paper_b64": 48000, "paper_fast": 48000}
    | {name: 4000 for name in SHIPPED_CONTROLLERS if name.startswith(("stlpy_", "hard_"))}
    | {"random_multitarget_long": 12000}
)


def test_the_long_random_multitarget_config_is_the_shipped_task_with_the_stated_changes():
    long, base = (
        tomllib.loads((ROOT / "configs" / f"{n}.toml").read_text())
        for n in ("random_multitarget_long", "stlpy_random_multitarget")
    )
    for group in ("group1", "group2", "group3"):
        base["scenario"]["objects"][group]["order"] = "nearest"
    base["solve"] |= {"n": 1500, "solver": "hybrid"}
    base["cluster"] = {"features": "signature", "min_share": 0.04}
    base["classify"]["pooling"] = "rows"
    base["train"] |= {"n_train": 12000, "epochs": 100, "pooling": "rows"}
    base["train"]["imitation"] = {"weight": 1.0, "anneal_epochs": 30, "pretrain_passes": 100}
    assert long == base  # sorting rows keeps each task (tests/scenarios/test_task.py)


def test_the_fast_paper_config_keeps_the_paper_sizes_and_changes_the_solver_and_training():
    fast, b64 = (
        load_experiment(ROOT / "configs" / f"{n}.toml") for n in ("paper_fast", "paper_b64")
    )
    assert fast.solve.solver == "hybrid" and fast.train.controller.compile
    assert (fast.solve.n, fast.solve.seed, fast.solve.ipopt) == (1000, 0, b64.solve.ipopt)
    assert (b64.solve.n, b64.solve.seed) == (1000, 0)
    eager = dataclasses.replace(
        fast.train.controller, compile=False, adam_beta2=0.999, rollback=0.0, keep_epoch="last"
    )
    same = dataclasses.replace(
        fast,
        solve=b64.solve,
        classify=dataclasses.replace(fast.classify, keep_epoch="last"),
        train=dataclasses.replace(fast.train, controller=eager),
    )
    assert same == b64


def test_shipped_configs_train_the_controllers_they_trained_before_the_nesting():
    paths = sorted((ROOT / "configs").glob("*.toml"))
    assert {p.stem.removesuffix("_unfiltered") for p in paths} == set(SHIPPED_CONTROLLERS)
    for path in paths:
        name = path.stem.removesuffix("_unfiltered")
        train = load_experiment(path).train
        assert train.controller == SHIPPED_CONTROLLERS[name], path.name
        assert train.n_train == SHIPPED_N_TRAIN[name] and not train.init_from_single
        assert train.controller.cell == "lstm" and train.controller.seed == 0


def test_train_table_holds_the_controller_options_beside_its_own_keys(tmp_path):
    cfg = checked_config({"train": {"n_train": 5, "epochs": 3, "hidden": 8, "workers": 2}})
    assert cfg.train.controller == ControllerOptions(epochs=3, hidden=8)
    assert (cfg.train.n_train, cfg.train.workers) == (5, 2)
    written = tomllib.loads(dump_config(cfg))["train"]
    assert written["epochs"] == 3 and written["hidden"] == 8 and "controller" not in written
    path = tmp_path / "c.toml"
    path.write_text(dump_config(cfg))
    assert load_experiment(path) == cfg


def test_a_controller_table_under_train_is_an_unknown_key():
    with pytest.raises(ConfigError) as info:
        checked_config({"train": {"controller": {"epochs": 3}}})
    assert str(info.value).startswith(
        "train.controller: unknown key (known: adam_beta2, batch_size, cell,"
    )


def test_finetune_options_are_the_controller_options_with_the_finetuning_fields():
    train = checked_config(
        {"train": {"lr_schedule": "cosine", "warmup_epochs": 2, "finetune_epochs": 4}}
    ).train
    assert train.finetune_options() == ControllerOptions(
        epochs=4, lr=1e-3, lr_schedule="constant", warmup_epochs=0.0, temperature_start=20.0
    )


def test_a_train_config_pickles_for_the_worker_processes():
    train = checked_config({"train": {"epochs": 7, "seed": 3}}).train
    assert pickle.loads(pickle.dumps(train)) == train
    assert (train.controller.epochs, train.seed) == (7, 3)
    with pytest.raises(AttributeError, match="no attribute 'epochs'"):
        _ = train.epochs  # a controller's field is read as train.controller.epochs


@dataclasses.dataclass(frozen=True)
class Inner:
    seed: int = 0


@dataclasses.dataclass(frozen=True)
class Outer:
    seed: int = 0
    inner: Inner = dataclasses.field(default_factory=Inner, metadata=nested(inline=True))


def test_an_inline_field_whose_keys_collide_with_its_holder_is_refused():
    with pytest.raises(TypeError, match="Outer: keys seed appear twice in its table"):
        table_keys(Outer)


# Free text, or a name looked up in a registry that plugins extend.
OPEN_STRINGS = {
    "solve.ray_address",
    "train.ray_address",
    "scenario.name",
    "train.controller_class",
}


def test_every_string_key_with_a_closed_set_of_values_is_a_literal_checked_at_load():
    strings = {".".join(p) for p, tp, _ in LEAVES if tp is str}
    assert strings == OPEN_STRINGS
    literals = [(p, tp) for p, tp, _ in LEAVES if typing.get_origin(tp) is Literal]
    assert {"evaluate.simulate_rule", "evaluate.simulate_pool", "refine.label", "refine.keep",
            "train.cell", "train.lr_schedule", "solve.solver", "solve.executor",
            "cluster.criterion"} <= {".".join(p) for p, _ in literals}  # fmt: skip
    for path, tp in literals:
        with pytest.raises(ConfigError) as info:
            checked_config(_nest(path, "no-such-choice"))
        choices = typing.get_args(tp)
        assert str(info.value).startswith(f"{'.'.join(path)} must be {choices[0]}")
        assert str(info.value).endswith("got 'no-such-choice'")


# ------------------------------------------------------------- the probe's reproducers


def _write(tmp_path: Path, text: str | bytes, name: str = "c.toml") -> Path:
    path = tmp_path / name
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text, encoding="utf-8")
    return path


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("solve = 5\n", "solve must be a table, got 5"),
        ('solve = "abc"\n', "solve must be a table, got 'abc'"),
        ("scenario = 5\n", "scenario must be a table, got 5"),
        ("[solve]\nipopt = 5\n", "solve.ipopt must be a table, got 5"),
        ("[solve]\nn = {a = 1}\n", "solve.n must be an integer, got {'a': 1}"),
        ("[scenario]\nhorizon = [1]\n", "scenario.horizon must be an integer, got [1]"),
    ],
)
def test_a_value_of_the_wrong_nesting_is_refused_naming_it(tmp_path, text, message):
    with pytest.raises(ConfigError) as info:
        load_experiment(_write(tmp_path, text))
    assert str(info.value) == message


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"scenario": {"\n": 0}}, "scenario.\\n: unknown key (known: R, "),
        ({"solve": {"a\nb": 1}}, "solve.a\\nb: unknown key (known: batched, "),
        ({"x\ny": {}}, "x\\ny: unknown section (known: ablation, classify, "),
    ],
)
def test_unknown_keys_with_control_characters_are_named_on_one_line(data, message):
    with pytest.raises(ConfigError) as info:
        checked_config(data)
    assert str(info.value).startswith(message) and "\n" not in str(info.value)


def test_non_utf8_config_file_is_refused_in_one_line(tmp_path):
    path = _write(tmp_path, b"[solve]\nn = 3 # caf\xe9\n")
    with pytest.raises(ConfigError, match=r"c\.toml: not UTF-8 text \(invalid byte at offset 19\)"):
        load_experiment(path)


def test_config_file_with_a_byte_order_mark_loads(tmp_path):
    assert load_experiment(_write(tmp_path, b"\xef\xbb\xbf[solve]\nn = 3\n")).solve.n == 3


def test_config_nested_deeper_than_the_limit_is_refused(tmp_path):
    with pytest.raises(ConfigError, match="nested deeper than 16 levels"):
        load_experiment(_write(tmp_path, "[scenario]\ngoal = " + "[" * 3000 + "]" * 3000 + "\n"))
    with pytest.raises(ConfigError, match="nested deeper than 16 levels"):
        load_experiment(_write(tmp_path, "[scenario]\ngoal = " + "[" * 20 + "]" * 20 + "\n"))
    with pytest.raises(ConfigError, match="nested deeper than 16 levels"):
        checked_config({"solve": {"n": [[[[[[[[[[[[[[[[[[1]]]]]]]]]]]]]]]]]]}})


@pytest.mark.parametrize("section", ["solve", "cluster", "classify", "train", "evaluate"])
def test_negative_and_too_large_seeds_are_refused_in_every_section(section):
    with pytest.raises(ConfigError) as info:
        checked_config({section: {"seed": -1}})
    assert str(info.value) == f"{section}.seed must be >= 0, got -1"
    with pytest.raises(ConfigError, match=rf"^{section}\.seed must be <= 4294967295"):
        checked_config({section: {"seed": MAX_SEED + 1}})
    assert getattr(checked_config({section: {"seed": MAX_SEED}}), section).seed == MAX_SEED


def test_scenario_value_of_the_wrong_type_names_the_key_before_any_comparison():
    with pytest.raises(ConfigError) as info:
        checked_config({"scenario": {"clearance": "x"}})
    assert str(info.value) == "scenario.clearance must be a number, got 'x'"
    with pytest.raises(ConfigError, match=r"^scenario\.obstacle_radius\[1\] must be a number"):
        checked_config({"scenario": {"obstacle_radius": [1.5, "2"]}})


NAN, INF = math.nan, math.inf


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"train": {"control_eps": NAN}}, "train.control_eps must be a finite number, got nan"),
        ({"train": {"finetune_lr": NAN}}, "train.finetune_lr must be a finite number, got nan"),
        (
            {"scenario": {"init_speed": [NAN, 1]}},
            "scenario.init_speed[0] must be a finite number, got nan",
        ),
        ({"scenario": {"R": [INF, 1]}}, "scenario.R[0] must be a finite number, got inf"),
        ({"scenario": {"clearance": NAN}}, "scenario.clearance must be a finite number, got nan"),
        (
            {"scenario": {"init_theta": [-INF, INF]}},
            "scenario.init_theta[0] must be a finite number, got -inf",
        ),
        (
            {"scenario": {"obstacle_region": [[2, 3], [14, INF]]}},
            "scenario.obstacle_region[1][1] must be a finite number, got inf",
        ),
        ({"solve": {"ipopt": {"tol": INF}}}, "solve.ipopt.tol must be a finite number, got inf"),
        ({"scenario": {"gamma": 10**400}}, "scenario.gamma must be a finite number, got 1"),
    ],
)
def test_non_finite_numbers_are_refused_naming_the_entry(data, message):
    with pytest.raises(ConfigError) as info:
        checked_config(data)
    assert str(info.value).startswith(message)


@pytest.mark.parametrize(
    ("data", "where"),
    [
        ({"scenario": {"horizon": NAN}}, "scenario.horizon"),
        (
            {"scenario": {"objects": {"goal": {"center": [[0, NAN]]}}}},
            "scenario.objects.goal.center[0][1]",
        ),
    ],
)
def test_a_nan_anywhere_is_refused_where_the_file_is_read(data, where):
    """A nan equals nothing, itself included: the file reader refuses it before any section
    or scenario reads its keys (a configuration must equal itself read again)."""
    with pytest.raises(ConfigError, match=f"^{re.escape(where)} must be a finite number, got nan$"):
        config_from_dict(data)


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"train": {"threads": 0}}, "train.threads must be >= 1, got 0"),
        ({"classify": {"hidden_a": []}}, "classify.hidden_a must not be empty, got []"),
        ({"classify": {"hidden_b": [64, 0]}}, "classify.hidden_b[1] must be >= 1, got 0"),
        ({"classify": {"val_fraction": 1}}, "classify.val_fraction must be in [0, 1), got 1.0"),
        ({"solve": {"workers": -1}}, "solve.workers must be >= 0, got -1"),
        ({"solve": {"ipopt": {"random_scale": 0}}}, "solve.ipopt.random_scale must be in (0, 1]"),
        ({"solve": {"batched": {"chunk": 0}}}, "solve.batched.chunk must be >= 1, got 0"),
        ({"cluster": {"max_samples": 1}}, "cluster.max_samples must be 0 or >= 2, got 1"),
        ({"cluster": {"weights": [1, 1, 0, -1, 0]}}, "cluster.weights[3] must be >= 0, got -1.0"),
        ({"evaluate": {"cases": -1}}, "evaluate.cases must be >= 0, got -1"),
        ({"scenario": {"n_obstacles": -1}}, "scenario.n_obstacles must be >= 0, got -1"),
        ({"scenario": {"clearance": -0.5}}, "scenario.clearance must be >= 0, got -0.5"),
        ({"scenario": {"mass": 0}}, "scenario.mass must be > 0, got 0.0"),
        ({"scenario": {"init_speed": [1, 0.5]}}, "scenario.init_speed must be [min, max] with"),
        ({"scenario": {"transits": []}}, "scenario.transits must not be empty"),
        (
            {"scenario": {"transits": [[[0, 7], [3, 10]], [[13, 7], [13, 10]]]}},
            "scenario.transits[1] must be [[x_min, y_min], [x_max, y_max]] with each min",
        ),
        ({"scenario": {"u_min": [-2, 10]}}, "scenario.u_min must be below u_max [2.0, 10.0]"),
        ({"scenario": {"u_max": [2]}}, "scenario.u_max must be a list of 2 entries, got [2]"),
        (
            {"cluster": {"weights": [1, 1]}},
            "cluster.weights must have 0 or 5 entries (one per state component",
        ),
        (
            {
                "solve": {
                    "batched": {"zero_start": False, "heuristic_starts": False, "random_starts": 0}
                }
            },
            "solve.batched: no starts enabled",
        ),
    ],
)
def test_out_of_range_values_are_refused_naming_the_key(data, message):
    with pytest.raises(ConfigError) as info:
        checked_config(data)
    assert str(info.value).startswith(message)


def test_options_built_from_python_raise_value_errors_naming_the_field():
    cases = [
        (lambda: IpoptOptions(max_iter=0), "ipopt.max_iter must be >= 1, got 0"),
        (lambda: BatchedOptions(lr=math.nan), "batched.lr must be a finite number, got nan"),
        (lambda: ClassifierOptions(hidden_a=()), "classify.hidden_a must not be empty, got []"),
        (lambda: ControllerOptions(seed=-3), "train.seed must be >= 0, got -3"),
        (lambda: ControllerOptions(epochs=2.0), "train.epochs must be an integer, got 2.0"),
        (
            lambda: ReachViaTransit(clearance=math.nan),
            "clearance must be a finite number, got nan",
        ),
        (lambda: ReachViaTransit(horizon=True), "horizon must be an integer, got True"),
        (
            lambda: build_scenario(ScenarioConfig(options=(("gamma", -1),))),
            "scenario.gamma must be >= 0, got -1.0",
        ),
    ]
    for build, message in cases:
        with pytest.raises(ValueError) as info:
            build()
        assert isinstance(info.value, ConfigError) and str(info.value) == message


def test_python_values_are_normalised_as_a_config_file_reads_them():
    sc = ReachViaTransit(R=[10, 1], goal=[[6, 14], [10, 16]], gamma=0)
    assert sc.R == (10.0, 1.0) and type(sc.R[0]) is float and type(sc.gamma) is float
    assert sc.goal == ((6.0, 14.0), (10.0, 16.0))
    assert ClassifierOptions(hidden_a=[8]).hidden_a == (8,)
    assert ClassifierOptions(threads=None).threads is None


# ---------------------------------------------------------------- the declared ranges


def test_interval_rules_state_and_enforce_their_bounds_by_hand():
    assert at_least(0).describe() == ">= 0" and at_least(0).contains(0)
    assert not at_least(0).contains(-1e-300)
    assert positive().describe() == "> 0" and not positive().contains(0)
    assert positive().contains(5e-324)
    half_open = between(0, 1, hi_open=True)
    assert half_open.describe() == "in [0, 1)"
    assert [half_open.contains(v) for v in (-0.1, 0, 0.5, 1)] == [False, True, True, False]
    assert between(0, 1, lo_open=True).describe() == "in (0, 1]"
    assert Interval(lo=2, also=(0,)).describe() == "0 or >= 2"
    assert [Interval(lo=2, also=(0,)).contains(v) for v in (0, 1, 2)] == [True, False, True]


def _sections() -> list[tuple[tuple[str, ...], type]]:
    """Every options dataclass a config reads, with the path of its table."""
    hints = typing.get_type_hints(ExperimentConfig)
    out = [(("scenario",), SCENARIOS[ScenarioConfig.name])]
    stack = [((name,), hints[name]) for name in hints if name != "scenario"]
    while stack:
        path, cls = stack.pop()
        out.append((path, cls))
        sub = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if dataclasses.is_dataclass(sub[f.name]):  # inline options share their holder's
                stack.append((path if is_inline(f) else (*path, f.name), sub[f.name]))
    return out


def _leaves() -> list[tuple[tuple[str, ...], Any, dataclasses.Field]]:
    """Every key of every section: its path, type hint and field."""
    out = [(("scenario", "name"), str, dataclasses.fields(ScenarioConfig)[0])]
    for path, cls in _sections():
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if not dataclasses.is_dataclass(hints[f.name]):
                out.append(((*path, f.name), hints[f.name], f))
    return out


LEAVES = _leaves()
KEYS = {".".join(path) for path, _, _ in LEAVES}


def test_the_enumeration_reaches_every_section_and_the_issues_keys():
    sections = {".".join(p) for p, _ in _sections()}
    assert sections == {
        "scenario", "solve", "solve.ipopt", "solve.batched", "cluster", "classify", "train",
        "train.imitation", "refine", "ablation", "evaluate",
    }  # fmt: skip
    assert {"solve.seed", "train.threads", "classify.hidden_a", "train.control_eps",
            "train.finetune_lr", "scenario.init_speed", "scenario.R", "scenario.clearance",
            "solve.ipopt.tol", "solve.batched.chunk"} <= KEYS  # fmt: skip


def _numeric(tp: Any) -> bool:
    args = [a for a in typing.get_args(tp) if a is not type(None) and a is not Ellipsis]
    return tp in (int, float) or any(_numeric(a) for a in args)


def test_every_integer_key_declares_a_range_and_every_number_is_finite():
    for path, tp, f in LEAVES:
        if _numeric(tp) and int in (tp, *typing.get_args(tp)):
            bounds = [r for r in _intervals(field_rules(f)) if math.isfinite(r.lo)]
            assert bounds, ".".join(path)
        if _numeric(tp):
            with pytest.raises(ConfigError, match=re.escape(".".join(path))):
                checked_config(_nest(path, _replace_first_number(f.default, math.nan)))


def _intervals(rules: tuple) -> list[Interval]:
    """The intervals among ``rules``, those applied to each entry included."""
    out = []
    for rule in rules:
        out += _intervals(rule.rules) if isinstance(rule, Each) else [rule]
    return [r for r in out if isinstance(r, Interval)]


def _replace_first_number(value: Any, new: Any) -> Any:
    if isinstance(value, tuple):
        if not value:
            return [new]
        return [_replace_first_number(value[0], new), *value[1:]]
    return new


def _nest(path: tuple[str, ...], value: Any) -> dict:
    for key in reversed(path):
        value = {key: value}
    return value


@pytest.mark.parametrize(("path", "tp", "f"), LEAVES, ids=[".".join(p) for p, _, _ in LEAVES])
def test_every_scalar_bound_holds_as_its_message_states(path, tp, f):
    """At a closed bound the value is accepted; at an open one it is refused, with a message
    stating the bound; just beyond it is refused."""
    for rule in (r for r in field_rules(f) if isinstance(r, Interval)):
        for bound, is_open, outward in ((rule.lo, rule.lo_open, -1), (rule.hi, rule.hi_open, 1)):
            if math.isinf(bound) or bound in rule.also:
                continue
            beyond = bound + outward * (1 if tp is int or int in typing.get_args(tp) else 1e-9)
            for value, ok in ((bound, not is_open), (beyond, False)):
                data = _nest(path, value)
                if ok:
                    checked_config(data)
                    continue
                with pytest.raises(ConfigError) as info:
                    checked_config(data)
                assert str(info.value).startswith(f"{'.'.join(path)} must be {rule.describe()}")


# --------------------------------------------- property: every key refuses wrong values

_tables = st.dictionaries(st.text(max_size=5), st.integers(), max_size=2)
_text = st.text(max_size=12)


def _wrong_type(tp: Any) -> st.SearchStrategy:
    """Values that a field of type ``tp`` refuses whatever its range."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    nesting = _tables | st.lists(st.integers(), max_size=2)
    if origin is Literal:
        return _text.filter(lambda s: s not in args) | st.integers() | st.booleans() | _tables
    if origin in (typing.Union, types.UnionType):
        return _wrong_type(next(a for a in args if a is not type(None)))
    if tp is bool:
        return st.integers() | st.floats() | _text | nesting
    if tp is int:
        return st.floats() | st.booleans() | _text | nesting
    if tp is float:
        non_finite = st.sampled_from([math.nan, math.inf, -math.inf, 10**400, -(10**400)])
        return non_finite | st.booleans() | _text | nesting
    if tp is str:
        return st.integers() | st.floats() | st.booleans() | nesting
    if origin is tuple:
        scalars = st.integers() | st.floats() | _text | st.booleans() | _tables
        if args[-1] is Ellipsis:
            return scalars | _wrong_type(args[0]).map(lambda v: [v])
        entry = st.integers(0, len(args) - 1).flatmap(
            lambda i: _wrong_type(args[i]).map(lambda v, i=i: (i, v))
        )
        wrong_length = st.lists(st.floats(0, 1), max_size=4).filter(lambda v: len(v) != len(args))
        return scalars | wrong_length | entry.map(lambda iv: _with(_default_of(args), *iv))
    raise AssertionError(f"no wrong values for {tp}")  # pragma: no cover


def _default_of(args: tuple[Any, ...]) -> list:
    return [[0.0] * len(typing.get_args(a)) if typing.get_origin(a) else 0.0 for a in args]


def _with(values: Any, i: int, value: Any) -> list:
    out = list(values)
    out[i] = value
    return out


def _below(rule: Interval, integer: bool) -> st.SearchStrategy:
    if integer:
        lo = int(rule.lo) if not rule.lo_open else int(rule.lo) + 1
        return st.integers(max_value=lo - 1).filter(lambda v: v not in rule.also)
    below = st.floats(max_value=rule.lo, allow_nan=False, allow_infinity=False)
    return below.filter(lambda v: v <= rule.lo if rule.lo_open else v < rule.lo)


def _above(rule: Interval, integer: bool) -> st.SearchStrategy:
    if integer:
        hi = int(rule.hi) if not rule.hi_open else int(rule.hi) - 1
        return st.integers(min_value=hi + 1)
    above = st.floats(min_value=rule.hi, allow_nan=False, allow_infinity=False)
    return above.filter(lambda v: v >= rule.hi if rule.hi_open else v > rule.hi)


def _out_of_range(rule: Any, tp: Any, default: Any) -> st.SearchStrategy | None:
    """Values of the right type that ``rule`` refuses (``None``: it refuses none)."""
    integer = tp is int or int in typing.get_args(tp)
    if isinstance(rule, Interval):
        sides = [_below(rule, integer)] if math.isfinite(rule.lo) else []
        sides += [_above(rule, integer)] if math.isfinite(rule.hi) else []
        return st.one_of(sides) if sides else None
    if isinstance(rule, NonEmpty):
        return st.just([])
    if isinstance(rule, Ordered):
        return st.floats(-1e6, 1e6).map(lambda lo: [lo, lo - 1.0])
    if isinstance(rule, Box):
        return st.sampled_from([[[3, 1], [2, 4]], [[1, 4], [2, 3]], [[1, 1], [1, 2]]])
    if isinstance(rule, Each):
        entry_tp = typing.get_args(tp)[0]
        inner = [_out_of_range(r, entry_tp, None) for r in rule.rules]
        bad = st.one_of([s for s in inner if s is not None])
        shape = [a for a in typing.get_args(tp) if a is not Ellipsis]
        entries = (list(default) if default is not None else _default_of(tuple(shape))) or [None]
        return st.tuples(st.integers(0, len(entries) - 1), bad).map(
            lambda iv: _with(_thaw(entries), *iv)
        )
    raise AssertionError(f"no bad values for {rule}")  # pragma: no cover


def _thaw(value: Any) -> Any:
    return [_thaw(v) for v in value] if isinstance(value, tuple | list) else value


def _wrong_values(tp: Any, f: dataclasses.Field) -> st.SearchStrategy:
    ranges = [_out_of_range(r, tp, f.default) for r in field_rules(f)]
    return st.one_of([_wrong_type(tp), *(s for s in ranges if s is not None)])


@st.composite
def wrong_configs(draw: Any) -> tuple[str, dict]:
    """A config that sets one key of one section to a value that key refuses."""
    path, tp, f = draw(st.sampled_from(LEAVES))
    return ".".join(path), _nest(path, draw(_wrong_values(tp, f)))


def _names_key(message: str, key: str) -> bool:
    return re.match(rf"{re.escape(key)}[:\[ ]", message) is not None


@settings(max_examples=400, deadline=None)
@given(wrong_configs())
def test_every_key_refuses_wrong_values_in_one_line_naming_it(case):
    key, data = case
    with pytest.raises(ConfigError) as info:
        checked_config(data)
    message = str(info.value)
    assert _names_key(message, key), message
    assert "\n" not in message and len(message) < 400


@settings(
    max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(wrong_configs())
def test_cli_solve_refuses_a_wrong_value_in_one_line_and_writes_nothing(case):
    key, data = case
    with tempfile.TemporaryDirectory() as tmp:
        config, out = Path(tmp) / "bad.toml", Path(tmp) / "run"
        config.write_text(tomli_w.dumps(data), encoding="utf-8")
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            status = main(["solve", "--config", str(config), "--out", str(out)])
        lines = err.getvalue().splitlines()
        assert status == 2 and len(lines) == 1, lines
        assert lines[0].startswith("stlsynth: error: ")
        assert _names_key(lines[0].removeprefix("stlsynth: error: "), key), lines[0]
        assert not out.exists() or not any(out.iterdir())


@pytest.mark.parametrize(
    "text",
    [b"solve = 5\n", b'solve = "abc"\n', b"[solve]\nseed = -1\n", b"[x]\n\xff\xfe\n"],
)
def test_cli_solve_refuses_the_probes_config_files_in_one_line(tmp_path, capsys, text):
    config = _write(tmp_path, text)
    assert main(["solve", "--config", str(config), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("stlsynth: error: ")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    ("data", "key"),
    [
        ({"solve": {"workers": 2147483647}}, "solve.workers"),
        ({"train": {"threads": 2**62}}, "train.threads"),
        ({"classify": {"threads": 2**62}}, "classify.threads"),
        ({"train": {"hidden": 100000}}, "train.hidden"),
        ({"train": {"hidden": 2**62}}, "train.hidden"),
        ({"classify": {"hidden_a": [2**62]}}, "classify.hidden_a[0]"),
        ({"scenario": {"n_obstacles": 2**62}}, "scenario.n_obstacles"),
        ({"scenario": {"mass": 5e-324}}, "scenario.mass"),
        ({"scenario": {"inertia": 1e308}}, "scenario.inertia"),
        ({"scenario": {"init_theta": [-1e308, 1e308]}}, "scenario.init_theta[0]"),
        ({"scenario": {"R": [1e308, 1]}}, "scenario.R[0]"),
        ({"scenario": {"gamma": 1e308}}, "scenario.gamma"),
        ({"scenario": {"u_max": [1e308, 10]}}, "scenario.u_max[0]"),
        ({"cluster": {"weights": [1e308, 1]}}, "cluster.weights[0]"),
        ({"solve": {"batched": {"lr": 1e308}}}, "solve.batched.lr"),
        ({"solve": {"ipopt": {"temperature": 1e308}}}, "solve.ipopt.temperature"),
        ({"refine": {"lr": 1e308}}, "refine.lr"),
        ({"train": {"control_eps": 1e308}}, "train.control_eps"),
        ({"train": {"grad_clip": 1e308}}, "train.grad_clip"),
        ({"solve": {"ipopt": {"control_eps": 1e308}}}, "solve.ipopt.control_eps"),
        ({"solve": {"batched": {"control_eps": 1e308}}}, "solve.batched.control_eps"),
        ({"solve": {"ipopt": {"tol": 1e308}}}, "solve.ipopt.tol"),
        ({"solve": {"ipopt": {"acceptable_tol": 1e308}}}, "solve.ipopt.acceptable_tol"),
        ({"scenario": {"clearance": 1e308}}, "scenario.clearance"),
        ({"scenario": {"horizon": 2**31}}, "scenario.horizon"),
        ({"scenario": {"init_speed": [-1e308, 1.0]}}, "scenario.init_speed[0]"),
        (
            {"scenario": {"workspace": [[-1e308, -1e308], [1e308, 1e308]]}},
            "scenario.workspace[0][0]",
        ),
        ({"scenario": {"max_tries": 2**40}}, "scenario.max_tries"),
        ({"scenario": {"obstacle_radius": [1.0, 1e308]}}, "scenario.obstacle_radius[1]"),
        ({"train": {"finetune_lr": 1e308}}, "train.finetune_lr"),
        ({"cluster": {"weights": [0, 0, 0, 0, 0]}}, "cluster.weights"),
        ({"cluster": {"kmax": 2**62}}, "cluster.kmax"),
        ({"cluster": {"n_landmarks": 2**62}}, "cluster.n_landmarks"),
        ({"cluster": {"mds_dims": 2**40}}, "cluster.mds_dims"),
        ({"solve": {"ipopt": {"max_iter": 2**31}}}, "solve.ipopt.max_iter"),
        ({"solve": {"batched": {"iterations": 2**62}}}, "solve.batched.iterations"),
        ({"solve": {"batched": {"chunk": -(2**62)}}}, "solve.batched.chunk"),
    ],
)
def test_extreme_finite_values_are_refused_at_load_naming_the_key(data, key):
    with pytest.raises(ConfigError, match="^" + re.escape(key) + " must be ") as info:
        checked_config(data)
    assert "\n" not in str(info.value) and "--" not in str(info.value)


TOML_VALUES = st.recursive(
    st.integers(-(2**63), 2**63 - 1)
    | st.floats(allow_nan=False)
    | st.booleans()
    | st.text(st.characters(codec="utf-8", exclude_categories=["Cs"]), max_size=8),
    lambda inner: st.lists(inner, max_size=3),
    max_leaves=6,
)


@given(
    st.sampled_from(["solve", "train", "cluster", "scenario"]),
    st.lists(st.from_regex(r"k_[a-z0-9_]{0,8}", fullmatch=True), min_size=1, max_size=3),
    TOML_VALUES,
)
def test_an_override_sets_the_value_that_toml_text_of_it_reads_as(section, path, value):
    data = {"solve": {"n": 3, "ipopt": {"tol": 1e-6}}, "train": {"epochs": 2}}
    text = tomli_w.dumps({"v": value})[len("v = ") :].strip()
    out = with_overrides(data, [f"{section}.{'.'.join(path)}={text}"])
    table = out[section]
    for key in path[:-1]:
        table = table[key]
    assert table[path[-1]] == value and type(table[path[-1]]) is type(value)
    assert data == {"solve": {"n": 3, "ipopt": {"tol": 1e-6}}, "train": {"epochs": 2}}
    untouched = {k: v for k, v in out.items() if k != section}
    assert untouched == {k: v for k, v in data.items() if k != section}


def test_overrides_apply_in_order_and_a_bare_word_is_a_string():
    out = with_overrides({}, ["solve.n=3", "solve.n = 5", "scenario.name=reach_via_transit"])
    assert out == {"solve": {"n": 5}, "scenario": {"name": "reach_via_transit"}}
    assert with_overrides({}, ["train.hidden=[16, 16]"]) == {"train": {"hidden": [16, 16]}}


@pytest.mark.parametrize(
    ("assignment", "message"),
    [
        ("solve.n", "override 'solve.n' must be section.key=value"),
        ("solve=3", "override 'solve=3' must be section.key=value"),
        ("solve..n=3", "override 'solve..n=3' must be section.key=value"),
        ("solve.n.x=3", "override 'solve.n.x=3': solve.n is not a table"),
        ("nope.x=3", "nope: unknown section"),
    ],
)
def test_a_malformed_override_is_one_line_naming_it(assignment, message):
    with pytest.raises(ConfigError) as info:
        with_overrides({"solve": {"n": 3}}, [assignment])
    assert str(info.value).startswith(message) and "\n" not in str(info.value)


def test_cli_set_overrides_the_configuration_that_the_run_folder_records(tmp_path, capsys):
    out = tmp_path / "r"
    argv = ["solve", "--out", str(out), "--set", "solve.n=2", "--set", "solve.solver=batched"]
    argv += ["--set", "solve.batched.iterations=5", "--set", "solve.workers=1"]
    assert main(argv) == 0
    recorded = load_experiment(out / "config.toml")
    assert (recorded.solve.n, recorded.solve.solver) == (2, "batched")
    assert recorded.solve.batched.iterations == 5
    capsys.readouterr()
    assert main(["solve", "--out", str(tmp_path / "s"), "--set", "solve.n=-1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["stlsynth: error: solve.n must be >= 1, got -1"]
    assert not (tmp_path / "s").exists()
