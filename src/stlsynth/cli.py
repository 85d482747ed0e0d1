"""The ``stlsynth`` command line.

Its sub-commands: ``check-spec``; ``check-scenario``, the contract checks of
:func:`stlsynth.checks.check_scenario`; ``configs``, the built-in configurations; one per stage
of :data:`stlsynth.stages.PIPELINE`, built from the stage's declaration
(:class:`~stlsynth.stages.Stage`); and ``run``, every stage.

Errors caused by the user's input (:class:`~stlsynth.errors.StlsynthError`, a missing or
unreadable file, a bad option) are printed as one line on stderr, and the exit status is 2.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from stlsynth.errors import StlsynthError
from stlsynth.rundir import RunDir
from stlsynth.scenarios import build_scenario
from stlsynth.stages import PIPELINE, Stage

if TYPE_CHECKING:
    from stlsynth.config import ExperimentConfig
    from stlsynth.scenarios import Scenario

__all__ = ["main"]


class _Parser(argparse.ArgumentParser):
    """argparse, but usage errors are one line and exit with status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def _json_row(index: int, rho: float, satisfied: bool) -> str:
    """One strict-JSON line of ``check-spec --json``: a non-finite robustness is null, as text."""
    row: dict[str, object] = {"signal": index, "robustness": rho, "satisfied": satisfied}
    if not np.isfinite(rho):
        row["robustness"] = None
        row["robustness_text"] = "nan" if np.isnan(rho) else ("inf" if rho > 0 else "-inf")
    return json.dumps(row, allow_nan=False)


def _check_spec(args: argparse.Namespace) -> int:
    from stlsynth.signals import load_signal
    from stlsynth.stl import Exact, Smooth, parse, robustness

    phi = parse(args.formula)
    signal = load_signal(args.signal)
    semantics = Exact() if args.temperature is None else Smooth(args.temperature)
    rho = robustness(phi, signal, semantics).numpy()
    exact = rho if args.temperature is None else robustness(phi, signal).numpy()
    sat = exact > 0
    if args.json:
        for i, (r, s) in enumerate(zip(rho.tolist(), sat.tolist())):
            print(_json_row(i, r, s))
    else:
        label = (
            "robustness"
            if args.temperature is None
            else f"smooth robustness (k={args.temperature})"
        )
        print(f"formula: {phi}")
        for i, (r, s) in enumerate(zip(rho.tolist(), sat.tolist())):
            print(f"signal {i}: {label} = {r:.6g}, {'satisfied' if s else 'violated'}")
        if len(sat) > 1:
            print(f"satisfied: {int(sat.sum())} of {len(sat)}")
    return 0


def _stage_config(stage: Stage, args: argparse.Namespace) -> ExperimentConfig:
    """The configuration a stage's sub-command runs with: ``--config`` (default: the
    built-in quick one for the first stage, the run folder's own for the others), with the
    ``--set`` assignments and the keys its options override."""
    from stlsynth.builtin_configs import resolve_config
    from stlsynth.config import config_from_dict, read_config_dict, with_overrides

    if stage.creates_folder or args.config:
        path = resolve_config(args.config)
    else:
        path = RunDir(args.run).config
        if not path.is_file():
            first = PIPELINE[0].name
            raise StlsynthError(
                f"{path} does not exist: run 'stlsynth {first} --out {args.run}' first"
            )
    data = with_overrides(read_config_dict(path), args.set)
    for argument in stage.arguments:
        value = getattr(args, argument.dest)
        if argument.overrides and value is not None:
            section, key = argument.overrides.split(".")
            data[section] = {**data.get(section, {}), key: value}
    return config_from_dict(data)  # checked in full by the stage (stages.base.checked)


def _check_folder(value: str, flag: str) -> None:
    """Refuse an empty or blank run folder (it would mean the current directory)."""
    if not value.strip():
        raise StlsynthError(f"{flag} must name a run folder, got {value!r}")


def _run_stage(stage: Stage, args: argparse.Namespace) -> int:
    """A stage's sub-command: run it on the folder, print what it says of its result."""
    from stlsynth.progress import TqdmProgress

    if stage.creates_folder:
        _check_folder(args.out, "--out")
    else:
        _check_folder(args.run, "--run")
    config = _stage_config(stage, args)
    rundir = RunDir(args.out if stage.creates_folder else args.run)
    options = {a.dest: getattr(args, a.dest) for a in stage.arguments if not a.overrides}
    force = getattr(args, "force", False)
    result = stage.run(config, rundir, force=force, progress=TqdmProgress, **options)
    if not stage.creates_folder:
        _record_config(rundir, config)
    print(stage.describe(result, config, rundir))
    return 0


def _record_config(rundir: RunDir, config: ExperimentConfig) -> None:
    """Make the run folder's ``config.toml`` the configuration a stage just ran with (one
    given by ``--config``, ``--set`` or a stage option), so that the next command without
    them uses it too."""
    from stlsynth.config import dump_config
    from stlsynth.io import atomic_write_text

    text = dump_config(config)
    if not rundir.config.is_file() or rundir.config.read_text(encoding="utf-8") != text:
        with rundir.lock():
            atomic_write_text(rundir.config, text)


def _run(args: argparse.Namespace) -> int:
    """``stlsynth run``: every stage; Table V and where the report is."""
    from stlsynth import stages
    from stlsynth.builtin_configs import resolve_config
    from stlsynth.config import config_from_dict, read_config_dict, with_overrides
    from stlsynth.progress import TqdmProgress
    from stlsynth.report import table_metrics, table_seeds

    _check_folder(args.out, "--out")
    data = with_overrides(read_config_dict(resolve_config(args.config)), args.set)
    config = config_from_dict(data)  # checked in full by stages.run and run_seeds
    if args.seeds > 1:
        seeds = stages.run_seeds(
            config, args.out, args.seeds, force=args.force, progress=TqdmProgress
        )
        folder = RunDir(args.out)
        print(table_seeds(seeds), end="")
        print(f"report: {folder.report}\nover {args.seeds} seeds: {folder.seeds_table}")
        return 0
    results = stages.run(config, args.out, force=args.force, progress=TqdmProgress)
    print(table_metrics(results["evaluate"].metrics), end="")
    print(f"report: {results['report']}")
    return 0


def _positive(text: str) -> int:
    """An argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}")
    return value


def _add_check_spec(sub: argparse._SubParsersAction) -> None:
    check = sub.add_parser(
        "check-spec",
        help="robustness of a formula on a signal file",
        description="Print the robustness of FORMULA on each signal in FILE and whether the "
        "signal satisfies it. Predicates are comparisons on components, e.g. "
        "'G[0,10] (x[0] > 1 -> F[0,3] x[1] < 2)'.",
    )
    check.add_argument("formula", help="STL formula in stlsynth's text syntax")
    check.add_argument(
        "--signal",
        required=True,
        metavar="FILE",
        help=".npy of shape (T+1, n) or (B, T+1, n), or .csv of one signal: a row per step, "
        "a comma-separated column per component, an optional first row of names; CSV lines "
        "starting with # are comments, skipped",
    )
    check.add_argument(
        "--temperature",
        type=float,
        default=None,
        help="report the smooth (log-sum-exp) robustness with this temperature",
    )
    check.add_argument(
        "--json",
        action="store_true",
        help="print one strict JSON object per signal: signal, robustness, satisfied; a "
        "robustness that is not finite is written as null, with 'robustness_text' set to "
        "'inf', '-inf' or 'nan'",
    )
    check.set_defaults(handler=_check_spec)


def _scenario_class(target: str) -> Scenario:
    """The scenario of ``package.module:Class``, built with its defaults."""
    from stlsynth.plugins import concrete_class
    from stlsynth.scenarios import Scenario

    try:
        cls = concrete_class(target, Scenario)
    except ValueError as exc:
        text = str(exc)
        raise StlsynthError(text if repr(target) in text else f"{target}: {text}") from None
    except Exception as exc:  # the user's module fails as it is imported
        module = target.partition(":")[0]
        raise StlsynthError(
            f"{target}: importing module {module!r} raised {type(exc).__name__}: {exc}"
        ) from None
    try:
        return cls()
    except StlsynthError:
        raise
    except Exception as exc:
        raise StlsynthError(
            f"{target}: building it with its defaults raised {type(exc).__name__}: {exc}"
        ) from None


def _named_scenario(target: str) -> Scenario:
    """The scenario that ``check-scenario``'s argument names: a TOML file's or a built-in
    configuration's (its ``[scenario]``), or a class ``package.module:Class``."""
    from pathlib import Path

    from stlsynth.builtin_configs import resolve_config
    from stlsynth.config import load_config

    if ":" in target and not Path(target).is_file():
        return _scenario_class(target)
    return build_scenario(load_config(resolve_config(target)).scenario)


def _check_scenario(args: argparse.Namespace) -> int:
    """``stlsynth check-scenario``: the contract checks of a scenario and its system."""
    from stlsynth.checks import check_scenario

    scenario = _named_scenario(args.target)
    try:
        lines = check_scenario(scenario, samples=args.samples, seed=args.seed)
    except StlsynthError:
        raise
    except Exception as exc:  # a failure the checks did not foresee: still one line
        raise StlsynthError(f"check_scenario: {type(exc).__name__}: {exc}") from None
    print(f"{args.target}: {type(scenario).__name__} on {type(scenario.system).__name__}")
    for line in lines:
        print(f"  {line}")
    print("every check passed")
    return 0


def _add_check_scenario(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "check-scenario",
        help="check that a scenario and its system keep their contracts",
        description="Run stlsynth.checks.check_scenario: the system's torch and CasADi steps "
        "agree, controls keep their bounds, the sampler's instances have the right shapes "
        "and are reproducible, the environment describes them, CasADi's robustness and "
        "control cost agree with torch's. Prints what was checked; a failure is one line "
        "naming what fails, exit status 2.",
    )
    p.add_argument(
        "target",
        metavar="NAME|FILE|MODULE:CLASS",
        help="a built-in configuration's name or a TOML configuration (their [scenario] is "
        "built), or a Scenario class 'package.module:Class' (built with its defaults)",
    )
    p.add_argument("--samples", type=_positive, default=4, help="instances to try (default: 4)")
    p.add_argument("--seed", type=int, default=0, help="seeds the instances (default: 0)")
    p.set_defaults(handler=_check_scenario)


_CONFIG_HELP = "TOML file or built-in configuration name (default: quick)"


def _add_set(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override one key of the configuration (a TOML value, or plain text for a "
        "string), e.g. --set solve.n=20 --set classify.hidden_a=[16,16]; repeatable",
    )


def _configs(args: argparse.Namespace) -> int:
    """``stlsynth configs [show NAME]``: the built-in configurations, or one's text."""
    from stlsynth.builtin_configs import config_names, config_summary, resolve_config

    if args.action == "show":
        if args.name is None:
            raise StlsynthError("configs show needs the NAME of a built-in configuration")
        print(resolve_config(args.name).read_text(encoding="utf-8"), end="")
        return 0
    names = config_names()
    width = max(map(len, names))
    for name in names:
        print(f"{name:<{width}}  {config_summary(name)}")
    return 0


def _export(args: argparse.Namespace) -> int:
    """``stlsynth export``: a trained policy of a run folder as one ONNX file."""
    from stlsynth.stages.export import export_run

    _check_folder(args.run, "--run")
    print(export_run(args.run, args.policy, args.out))
    return 0


_EXPORT_DESCRIPTION = (
    "Write a trained policy of a run folder as one ONNX model that runs with onnxruntime "
    "alone: inputs x, environment and the recurrent state (zeros at the first step), outputs "
    "u and the next state; the specification, horizon, control bounds and configuration hash "
    "are in its metadata."
)


def _add_export(sub: argparse._SubParsersAction) -> None:
    short = "write a trained policy as one ONNX file (classifier and every controller)"
    p = sub.add_parser("export", help=short, description=_EXPORT_DESCRIPTION)
    p.add_argument("--run", required=True, help="the run folder")
    p.add_argument("--policy", choices=["single", "clustered", "refined"], default="clustered")
    p.add_argument("--format", choices=["onnx"], default="onnx")
    p.add_argument("--out", default=None, help="the file to write (default: RUN/POLICY.onnx)")
    p.set_defaults(handler=_export)


def _add_configs(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "configs",
        help="list the built-in configurations, or print one",
        description="List the built-in configurations (each usable as --config NAME), or "
        "print one with 'configs show NAME' to copy and edit it.",
    )
    p.add_argument("action", nargs="?", choices=["list", "show"], default="list")
    p.add_argument("name", nargs="?", help="the configuration to show")
    p.set_defaults(handler=_configs)


def _add_stage(sub: argparse._SubParsersAction, stage: Stage) -> None:
    """The sub-command of ``stage``: its folder, configuration, ``--force`` and options."""
    description = stage.description or stage.help[0].upper() + stage.help[1:] + "."
    p = sub.add_parser(stage.name, help=stage.help, description=description)
    if stage.creates_folder:
        p.add_argument("--config", help=_CONFIG_HELP)
        p.add_argument("--out", required=True, help=stage.folder_help)
    else:
        p.add_argument("--run", required=True, help=stage.folder_help)
        p.add_argument("--config", help="TOML configuration (default: the run's config.toml)")
    for a in stage.arguments:
        p.add_argument(
            a.flag, dest=a.dest, type=a.type, choices=a.choices, default=a.default, help=a.help
        )
    _add_set(p)
    if stage.force_help is not None:
        p.add_argument("--force", action="store_true", help=stage.force_help)
    p.set_defaults(handler=functools.partial(_run_stage, stage))


def _add_run(sub: argparse._SubParsersAction) -> None:
    names = ", ".join(s.name for s in PIPELINE)
    runp = sub.add_parser(
        "run",
        help=f"run every stage: {names}",
        description="Run the whole experiment; stages already done for the same configuration "
        "are skipped, so an interrupted run continues where it stopped.",
    )
    runp.add_argument("--config", help=_CONFIG_HELP)
    runp.add_argument("--out", default="runs/quick", help="run folder (default: runs/quick)")
    _add_set(runp)
    runp.add_argument("--force", action="store_true", help="recompute every stage")
    runp.add_argument(
        "--seeds",
        type=_positive,
        default=1,
        help="repeat the stages after clustering with this many training seeds, each in "
        "OUT/seeds/seed-<s>, and write every policy's mean and range to OUT/seeds.md "
        "(default: 1)",
    )
    runp.set_defaults(handler=_run)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``stlsynth`` command: ``check-spec``, ``check-scenario``,
    one sub-command per stage of :data:`stlsynth.stages.PIPELINE`, and ``run``."""
    from stlsynth.version import __version__

    parser = _Parser(prog="stlsynth", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"stlsynth {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    _add_check_spec(sub)
    _add_check_scenario(sub)
    _add_configs(sub)
    for stage in PIPELINE:
        _add_stage(sub, stage)
    _add_run(sub)
    _add_export(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.handler(args)
    except KeyboardInterrupt:
        print("stlsynth: interrupted; finished work is saved, rerun to resume", file=sys.stderr)
        return 130
    except (StlsynthError, OSError) as exc:
        message = " ".join(str(exc).split())
        print(f"stlsynth: error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
