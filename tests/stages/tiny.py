"""The tiny experiment of the stage tests: its configurations and a folder copier."""

from __future__ import annotations

import shutil
import sys

TINY = {
    "solve": {"n": 12, "solver": "batched", "workers": 1, "batched": {"iterations": 30}},
    "cluster": {"n_landmarks": 8, "mds_dims": 4},
    "classify": {"epochs": 5},
    "train": {"n_train": 24, "epochs": 2, "batch_size": 8, "hidden": 8},
}
REFINE = {"enabled": True, "rounds": 1, "epochs": 1, "classifier_epochs": 3, "keep": "last"}
FULL = {**TINY, "refine": REFINE, "evaluate": {"n_test": 16, "cases": 2}}
OTHER_SOLVE = {**TINY, "solve": {**TINY["solve"], "batched": {"iterations": 31}}}
STLSYNTH = [sys.executable, "-m", "stlsynth"]


def copy_folder(folder, tmp_path, name="run", without=()):
    """A copy of the run folder ``folder`` at ``tmp_path / name``, less ``without``."""
    copy = tmp_path / name
    shutil.copytree(folder, copy, ignore=shutil.ignore_patterns(*without))
    return copy
