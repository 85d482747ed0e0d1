"""The stages' shared checks: a stale checkpoint goes with its best epoch's file."""

from __future__ import annotations

import pytest

from stlsynth.checkpoints import save_module
from stlsynth.models import RNNController
from stlsynth.stages.common import drop_stale
from stlsynth.training import best_epoch_path


@pytest.mark.parametrize(
    ("key", "force", "dropped"), [("a", False, False), ("b", False, True), ("a", True, True)]
)
def test_drop_stale_deletes_a_stale_checkpoint_and_its_best_epochs_file(
    tmp_path, key, force, dropped
):
    path = tmp_path / "single.safetensors"
    model = RNNController(4, 2, [-1.0, -1.0], [1.0, 1.0], hidden=4)
    save_module(path, model, {"config_hash": "a", "epoch": 1})
    save_module(best_epoch_path(path), model, {"config_hash": "a", "epoch": 1})
    drop_stale(path, key, force=force)
    assert path.exists() == best_epoch_path(path).exists() == (not dropped)
