"""The layout of a run folder: :class:`RunDir`, which names every path in it and reads and
writes its artifacts through the ledger (see :mod:`stlsynth.rundir`)."""

from __future__ import annotations

import os
from contextlib import AbstractContextManager
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import numpy as np

from stlsynth.rundir.artifacts import ARRAYS, stage_of, summaries
from stlsynth.rundir.ledger import (
    LEDGER,
    artifact_name,
    read_artifact,
    read_json_artifact,
    read_npz_artifact,
    verify_artifact,
    write_artifact,
    write_json_artifact,
    write_npz_artifact,
)
from stlsynth.rundir.lock import LOCK, run_lock

__all__ = ["RunDir"]

_POLICY_FOLDERS = MappingProxyType(
    {
        "clustered": "models",
        "refined": "models/refined",
        "ensemble": "models/ensemble",
        "random": "models/random",
        "random_refined": "models/random/refined",
    }
)

_REFINED = ("refined", "random_refined")
"""The policies whose controllers go through refinement rounds."""


@dataclass(frozen=True)
class RunDir:
    """A run folder: every path in it, and its verified reads, recorded writes and lock.

    A path-like object (``Path(rundir)`` and ``open`` accept it), equal to another of the
    same folder. Nothing is created until something is written.

    Parameters
    ----------
    path
        The folder (a ``RunDir`` is accepted too).
    """

    path: Path

    def __init__(self, path: str | os.PathLike[str]):
        # Absolute, so that its paths name the same files whatever the working directory and
        # the ledger (which spells names relative to the folder) can tell them apart.
        object.__setattr__(self, "path", Path(path).absolute())

    def __fspath__(self) -> str:
        return os.fspath(self.path)

    def __str__(self) -> str:
        return str(self.path)

    # ------------------------------------------------------------------------ the layout

    @property
    def config(self) -> Path:
        """``config.toml``: the configuration the folder's stages ran with."""
        return self.path / "config.toml"

    @property
    def ledger(self) -> Path:
        """``artifacts.json``: the SHA-256 of every artifact."""
        return self.path / LEDGER

    @property
    def lock_file(self) -> Path:
        """``.lock``: present while a stage runs, holding its process id."""
        return self.path / LOCK

    @property
    def shards(self) -> Path:
        """``solve/``: the solve stage's shards and their manifest."""
        return self.path / "solve"

    @property
    def optimal(self) -> Path:
        """``optimal.npz``: the solve stage's :class:`~stlsynth.data.OptimalSet`."""
        return self.path / ARRAYS["solve"]

    @property
    def clusters(self) -> Path:
        """``clusters.npz``: cluster labels (N,), instance numbers (N,), features (N, d)."""
        return self.path / ARRAYS["cluster"]

    @property
    def rollouts(self) -> Path:
        """``evaluate.npz``: the test instances and every policy's rollouts on them."""
        return self.path / ARRAYS["evaluate"]

    @property
    def flights(self) -> Path:
        """``flown.npz``: the test episodes flown step by step (the monitor's interval at
        every step, the backup's switches), when the evaluation flies any."""
        return self.path / "flown.npz"

    @property
    def report(self) -> Path:
        """``report.md``."""
        return self.path / "report.md"

    @property
    def seeds(self) -> Path:
        """``seeds.json``: each policy's figures over several training seeds (a
        :class:`~stlsynth.results.SeedsResult`)."""
        return self.path / "seeds.json"

    @property
    def seeds_table(self) -> Path:
        """``seeds.md``: the table of :attr:`seeds`."""
        return self.path / "seeds.md"

    def seed_folder(self, seed: int) -> Path:
        """``seeds/seed-<seed>``: the run folder of the repetition ``seed`` >= 2 (the first
        is this folder)."""
        if _number(seed, "seed") < 2:
            raise ValueError(f"the first seed's run is the folder itself, not seed {seed}")
        return self.path / "seeds" / f"seed-{seed}"

    def summary(self, stage: str) -> Path:
        """The JSON summary of ``stage`` (``"cluster"``: ``clusters.json``, ...).

        Raises
        ------
        ValueError
            For a stage that writes no summary.
        """
        files = summaries()
        if stage not in files:
            raise ValueError(
                f"stage {stage!r} writes no summary (those that do: {', '.join(files)})"
            )
        return self.path / files[stage]

    def figure(self, name: str) -> Path:
        """``fig_<name>.png``: a figure of the report (``"clusters"``, ``"training"``...)."""
        return self.path / f"fig_{_plain(name, 'figure')}.png"

    def log(self, name: str) -> Path:
        """``logs/<name>.jsonl``: the epoch log of the network ``name``."""
        return self.path / "logs" / f"{_plain(name, 'log')}.jsonl"

    def logs(self) -> list[Path]:
        """The epoch logs in the folder, sorted by name."""
        return sorted((self.path / "logs").glob("*.jsonl"))

    def controller(
        self, policy: str, cluster: int | None = None, *, round: int | None = None
    ) -> Path:
        """The checkpoint of a controller.

        Parameters
        ----------
        policy
            ``"single"`` (the single-RNN baseline; no ``cluster``), ``"conditioned"`` (the
            train stage's mode-conditioned controller, ``train.conditioned``; no
            ``cluster``), ``"clustered"`` (the train stage's controller of a cluster),
            ``"refined"`` (the refine stage's),
            ``"ensemble"``, ``"random"`` or ``"random_refined"`` (the ablation stage's, see
            :class:`~stlsynth.config.AblationConfig`; the last the random partition's
            controllers refined as the refine stage refines the clusters').
        cluster
            The 1-based cluster number (cluster 1 is the largest); for ``"ensemble"`` the
            member's number.
        round
            ``"refined"`` and ``"random_refined"`` only: the controller after refinement
            round ``round`` >= 1 rather than the one the refined policy keeps.

        Raises
        ------
        ValueError
            For another policy, a cluster number or round that is missing, not a positive
            integer or not wanted.
        """
        if policy in ("single", "conditioned"):
            if cluster is not None or round is not None:
                raise ValueError(f"the {policy} controller has no cluster and no round")
            return self.path / "models" / f"{policy}.safetensors"
        folder = self._policy_folder(policy)
        role = "member" if policy == "ensemble" else "cluster"
        name = f"{role}-{_number(cluster, role)}"
        if round is not None:
            if policy not in _REFINED:
                raise ValueError(f"only refined controllers have rounds, not {policy!r} ones")
            name = f"round{_number(round, 'round')}-{name}"
        return folder / f"{name}.safetensors"

    def classifier(self, policy: str = "clustered", *, partial: bool = False) -> Path:
        """The checkpoint of a policy's classifier (``"clustered"``: Algorithm 2's;
        ``"refined"``: the refine stage's; ``"random"`` and ``"random_refined"``: the
        ablation stage's); ``partial``: a refined one while it trains."""
        folder = self._policy_folder(policy)
        if partial and policy not in _REFINED:
            raise ValueError("only a refined classifier is trained to a partial file")
        return folder / ("classifier.partial.safetensors" if partial else "classifier.safetensors")

    def _policy_folder(self, policy: str) -> Path:
        if policy not in _POLICY_FOLDERS:
            known = ", ".join(("single", "conditioned", *_POLICY_FOLDERS))
            raise ValueError(f"unknown policy {policy!r} (known: {known})")
        return self.path / _POLICY_FOLDERS[policy]

    # ------------------------------------------------------------------------- integrity

    def name_of(self, path: str | os.PathLike[str]) -> str:
        """``path`` as the ledger names it: POSIX, relative to the folder."""
        return artifact_name(self.path, path)

    def stage_of(self, path: str | os.PathLike[str]) -> str:
        """The stage that writes the artifact ``path`` (see :func:`stage_of`)."""
        return stage_of(self.name_of(path))

    def read(self, path: str | os.PathLike[str], key: str | None = None) -> bytes:
        """:func:`read_artifact` of ``path`` (absolute, or relative to the folder)."""
        return read_artifact(self.path, path, key)

    def read_json(self, path: str | os.PathLike[str], key: str | None = None) -> dict:
        """:func:`read_json_artifact` of ``path``."""
        return read_json_artifact(self.path, path, key)

    def read_npz(self, path: str | os.PathLike[str], key: str | None = None) -> dict:
        """:func:`read_npz_artifact` of ``path``."""
        return read_npz_artifact(self.path, path, key)

    def verify(self, path: str | os.PathLike[str]) -> str | None:
        """:func:`verify_artifact` of ``path``: its recorded configuration hash."""
        return verify_artifact(self.path, path)

    def write(self, path: str | os.PathLike[str], data: bytes, key: str | None = None) -> None:
        """:func:`write_artifact` of ``data`` to ``path``."""
        write_artifact(self.path, path, data, key)

    def write_json(self, path: str | os.PathLike[str], obj: dict, key: str | None = None) -> None:
        """:func:`write_json_artifact` of ``obj`` to ``path``."""
        write_json_artifact(self.path, path, obj, key)

    def write_npz(
        self, path: str | os.PathLike[str], arrays: dict[str, np.ndarray], key: str | None = None
    ) -> None:
        """:func:`write_npz_artifact` of ``arrays`` to ``path``."""
        write_npz_artifact(self.path, path, arrays, key)

    def lock(self, *, create: bool = False) -> AbstractContextManager[None]:
        """:func:`run_lock` of the folder, for a ``with`` block."""
        return run_lock(self.path, create=create)


def _plain(name: str, what: str) -> str:
    """``name`` if it is a plain file name stem (no folder, not empty)."""
    if not isinstance(name, str) or not name or "/" in name or "\\" in name or name in (".", ".."):
        raise ValueError(f"a {what} name must be a plain file name, got {name!r}")
    return name


def _number(value: int | None, what: str) -> int:
    """``value`` if it is an integer >= 1."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{what} must be an integer >= 1, got {value!r}")
    return value
