"""Which stage writes which artifact of a run folder: the JSON summaries as the stages' result
types declare them, the arrays and the logs by their names."""

from __future__ import annotations

from types import MappingProxyType

from stlsynth.results import StageResult

__all__ = ["ARRAYS", "stage_of", "summaries"]

ARRAYS = MappingProxyType(
    {"solve": "optimal.npz", "cluster": "clusters.npz", "evaluate": "evaluate.npz"}
)
"""The ``.npz`` artifact each stage that has one writes."""


def summaries() -> dict[str, str]:
    """Every stage that writes a JSON summary, to its file: the ``stage`` and ``artifact``
    that its result type declares (:class:`~stlsynth.results.StageResult`)."""
    return StageResult.summaries()


def stage_of(name: str) -> str:
    """The stage that writes the artifact ``name`` (a path relative to the run folder)."""
    for table in (summaries(), ARRAYS):
        for stage, file in table.items():
            if name == file:
                return stage
    if name == "flown.npz":
        return "evaluate"
    if name == "seeds.json":
        return "seeds"
    if name == "logs/classifier.jsonl":
        return "classify"
    if name.startswith("logs/refine"):
        return "refine"
    if name.startswith(("logs/ensemble-", "logs/random-")):
        return "ablation"
    return "train" if name.startswith("logs/") else "solve"
