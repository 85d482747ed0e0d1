"""Fixtures of the stage tests: a solved run folder shared by every test of the package
(copy it before changing it)."""

from __future__ import annotations

import pytest

from stlsynth.config import config_from_dict
from stlsynth.stages import solve

from .tiny import TINY


@pytest.fixture(scope="session")
def solved(tmp_path_factory):
    """A run folder of TINY with the solve stage done (copy it before changing it)."""
    path = tmp_path_factory.mktemp("solved") / "run"
    solve.run(config_from_dict(TINY), path)
    return path
