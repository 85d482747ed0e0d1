"""Seeds and hashes stable across processes and runs."""

from __future__ import annotations

from stlsynth.hashing import stable_hash
from stlsynth.seeding import instance_rng


def test_seeds_and_hashes_are_stable():
    a = instance_rng(1, "solve", 3).uniform()
    assert a == instance_rng(1, "solve", 3).uniform()
    assert a != instance_rng(1, "solve", 4).uniform() != instance_rng(1, "test", 3).uniform()
    assert stable_hash({"b": 1, "a": [1, 2]}) == stable_hash({"a": [1, 2], "b": 1})
