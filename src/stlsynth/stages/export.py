"""A trained policy of a run folder as one ONNX file: the configuration, the scenario and
the policy's verified checkpoints loaded here, the file written by
:func:`stlsynth.export.export_policy` (which reads nothing of the run folder)."""

from __future__ import annotations

from pathlib import Path
from types import MappingProxyType

from stlsynth.config import load_config
from stlsynth.errors import StlsynthError
from stlsynth.export import export_policy
from stlsynth.rundir import RunDir
from stlsynth.scenarios import build_scenario
from stlsynth.stages.base import Folder
from stlsynth.stages.keys import stage_key
from stlsynth.stages.policies import load_policy, policy_keys

__all__ = ["EXPORTABLE", "export_run"]

EXPORTABLE = ("single", "clustered", "refined")
"""The policies of a run folder that export (see :func:`export_run`)."""

_WRITERS = MappingProxyType({"single": "train", "clustered": "classify", "refined": "refine"})
"""The stage that writes the first checkpoint of each exportable policy."""


def export_run(run: Folder, policy: str = "clustered", path: str | Path | None = None) -> Path:
    """Export a trained policy of a run folder as ONNX, with the run's metadata.

    Parameters
    ----------
    run
        The run folder (its ``config.toml`` and verified checkpoints are read).
    policy
        One of :data:`EXPORTABLE`: the single RNN, the classifier's clustered policy, or
        the refined one.
    path
        The file to write; default ``<run>/<policy>.onnx``.

    Returns
    -------
    Path
        The file written (:func:`~stlsynth.export.export_policy`), whose ``config_hash`` is
        the cache key of the stage that trained the policy.

    Raises
    ------
    StlsynthError
        One line: an unknown policy, a policy the run lacks, or a checkpoint that is not
        the one written for the run's configuration.
    """
    if policy not in EXPORTABLE:
        raise StlsynthError(f"policy must be one of {', '.join(EXPORTABLE)}, got {policy!r}")
    rundir = RunDir(run)
    first = rundir.classifier(policy) if policy != "single" else rundir.controller("single")
    if not first.is_file():
        raise StlsynthError(f"{first} does not exist: run the {_WRITERS[policy]} stage first")
    config = load_config(rundir.config)
    scenario = build_scenario(config.scenario)
    loaded = load_policy(rundir, policy, keys=policy_keys(config))
    target = Path(path) if path is not None else rundir.path / f"{policy}.onnx"
    return export_policy(
        loaded,
        scenario,
        target,
        name=policy,
        scenario_name=config.scenario.name,
        config_hash=stage_key(config, "refine" if policy == "refined" else "train"),
    )
