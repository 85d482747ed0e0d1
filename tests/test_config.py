"""Configuration: validation that names the key, TOML round trip."""

from __future__ import annotations

import pytest

from stlsynth.config import (
    ExperimentConfig,
    config_from_dict,
    dump_config,
    load_config,
)
from stlsynth.errors import ConfigError


def test_defaults_round_trip_through_toml(tmp_path):
    cfg = config_from_dict(
        {"scenario": {"horizon": 20, "goal": [[6, 14], [10, 16]]}, "refine": {"enabled": True}}
    )
    path = tmp_path / "c.toml"
    path.write_text(dump_config(cfg))
    assert load_config(path) == cfg
    assert config_from_dict({}) == ExperimentConfig()
    assert cfg.scenario.build().horizon == 20


@pytest.mark.parametrize(
    ("data", "match"),
    [
        ({"solve": {"n": "many"}}, r"solve\.n: must be an integer"),
        ({"solve": {"n": 0}}, r"solve\.n must be >= 1"),
        ({"solve": {"colour": 1}}, r"solve\.colour: unknown key"),
        ({"solve": {"solver": "newton"}}, r"solve\.solver: must be one of ipopt, batched, hybrid"),
        ({"solve": {"ipopt": {"max_iter": 0}}}, r"solve\.ipopt\.max_iter"),
        ({"solve": {"ipopt": {"tol": "small"}}}, r"solve\.ipopt\.tol: must be a number"),
        ({"solve": {"batched": {"dtype": "float16"}}}, r"solve\.batched\.dtype"),
        ({"solve": {"executor": "slurm"}}, r"solve\.executor"),
        ({"scenario": {"horizon": 0}}, r"scenario: horizon"),
        ({"scenario": {"name": "maze"}}, r"scenario\.name: unknown scenario"),
        ({"scenario": {"wind": 3}}, r"scenario: unknown option\(s\) wind"),
        ({"scenario": {"R": "ten"}}, r"^scenario"),
        ({"training": {}}, r"training: unknown section"),
        ({"refine": {"rounds": -1}}, r"refine\.rounds must be >= 0"),
        ({"refine": {"enabled": "yes"}}, r"refine\.enabled: must be true or false"),
        ({"refine": {"classifier_epochs": 0}}, r"refine\.classifier_epochs must be > 0"),
        ({"refine": {"label": "cheapest"}}, r"refine\.label must be objective or robustness"),
        ({"refine": {"keep": "first"}}, r"refine\.keep must be best or last"),
        ({"evaluate": {"simulate_rule": "x"}}, r"evaluate\.simulate_rule must be objective"),
        ({"train": {"warmup_epochs": 99}}, r"train\.warmup_epochs must be in \[0, epochs\]"),
        ({"train": {"workers": -2}}, r"train\.workers must be >= 0"),
        ({"train": {"cell": "transformer"}}, r"train\.cell: must be one of"),
        ({"evaluate": {"n_test": 0}}, r"evaluate"),
        ({"cluster": {"criterion": "gap"}}, r"cluster\.criterion: must be one of"),
        ({"cluster": {"weights": [1, "a"]}}, r"cluster\.weights\[1\]: must be a number"),
        ({"cluster": {"k_init": 5, "kmax": 3}}, r"cluster\.k_init"),
    ],
)
def test_bad_values_name_the_key(data, match):
    with pytest.raises(ConfigError, match=match):
        config_from_dict(data)


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[solve\nn = 3")
    with pytest.raises(ConfigError, match=r"bad\.toml"):
        load_config(bad)


def test_every_shipped_config_loads_and_the_unfiltered_ones_change_one_key():
    import dataclasses
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "configs"
    configs = {p.stem: load_config(p) for p in sorted(root.glob("*.toml"))}
    assert {"quick", "paper", "paper_b64"} <= set(configs)
    for name, cfg in configs.items():
        cfg.scenario.build()
        # The shipped experiments state the sampler they use rather than rely on its default.
        assert isinstance(dict(cfg.scenario.options).get("reject_infeasible"), bool), name
        if name.endswith("_unfiltered"):
            base = configs[name.removesuffix("_unfiltered")]
            options, base_options = dict(cfg.scenario.options), dict(base.scenario.options)
            assert options.pop("reject_infeasible") is False
            assert base_options.pop("reject_infeasible") is True
            assert options == base_options
            assert dataclasses.replace(cfg, scenario=base.scenario) == base
