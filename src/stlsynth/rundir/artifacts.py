"""Which stage writes which artifact of a run folder."""

from __future__ import annotations

from types import MappingProxyType

__all__ = ["ARRAYS", "SUMMARIES", "stage_of"]

SUMMARIES = MappingProxyType(
    {
        "cluster": "clusters.json",
        "classify": "classify.json",
        "train": "train.json",
        "refine": "refine.json",
        "ablation": "ablation.json",
        "evaluate": "evaluate.json",
    }
)
"""The JSON summary (the result, see :mod:`stlsynth.results`) each stage writes."""

ARRAYS = MappingProxyType(
    {"solve": "optimal.npz", "cluster": "clusters.npz", "evaluate": "evaluate.npz"}
)
"""The ``.npz`` artifact each stage that has one writes."""


def stage_of(name: str) -> str:
    """The stage that writes the artifact ``name`` (a path relative to the run folder)."""
    for table in (SUMMARIES, ARRAYS):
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
