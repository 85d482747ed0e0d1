"""Seeding: every random draw of a run comes from a generator named by the run's seed, the
stage and the item, so that a resumed or parallel run draws exactly what a serial one
draws."""

from __future__ import annotations

import zlib

import numpy as np

__all__ = ["instance_rng"]


def instance_rng(seed: int, stage: str, index: int) -> np.random.Generator:
    """The random generator of item ``index`` of ``stage``, derived from the run's ``seed``.

    A resumed or parallel run draws exactly what a serial one draws, because no item's
    randomness depends on the order in which items are processed.
    """
    return np.random.default_rng([int(seed), zlib.crc32(stage.encode()), int(index)])
