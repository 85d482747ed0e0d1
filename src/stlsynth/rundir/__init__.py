"""The run folder: :class:`RunDir` knows every path in it, and its integrity (recorded
content hashes of the artifacts, and the folder's lock).

Layout of a run folder, with the :class:`RunDir` member that names each path::

    config.toml                                 config
    artifacts.json                              ledger (the SHA-256 of every artifact)
    .lock                                       lock_file (while a stage runs: its pid)
    solve/                                      shards (and their manifest.json)
    optimal.npz                                 optimal (the OptimalSet)
    clusters.npz                                clusters (labels, index, features)
    clusters.json, classify.json, train.json,   summary(stage) (the stage's result,
    refine.json, evaluate.json                      see stlsynth.results)
    evaluate.npz                                rollouts (the test rollouts of every policy)
    fig_<name>.png                              figure(name)
    report.md                                   report
    flown.npz                                   flights (the episodes flown step by step)
    seeds.json, seeds.md                        seeds, seeds_table (over several seeds)
    seeds/seed-<s>/                             seed_folder(s) (the run of seed s >= 2)
    logs/<name>.jsonl                           log(name) (one JSON line per epoch)
    models/single.safetensors                   controller("single")
    models/conditioned.safetensors              controller("conditioned") (train.conditioned)
    models/cluster-<c>.safetensors              controller("clustered", c)
    models/classifier.safetensors               classifier("clustered")
    models/refined/cluster-<c>.safetensors      controller("refined", c)
    models/refined/round<r>-cluster-<c>.safetensors   controller("refined", c, round=r)
    models/refined/classifier.safetensors       classifier("refined")

Every artifact a stage writes (``optimal.npz``, ``clusters.npz``, the JSON summaries,
``evaluate.npz``, the epoch logs) is recorded in the folder's ``artifacts.json``: its
SHA-256 and, where given, the configuration hash it was computed for. A stage reads an
artifact only through :func:`read_artifact` (or its JSON and ``.npz`` forms, which the
methods of :class:`RunDir` call), which refuses, in one line naming the file, one whose
content is not what was recorded, one never recorded (a folder of an older version:
recompute the stage) and one computed for another configuration. Deleting a refused
file, or recomputing the stage that writes it, recovers.

A write records the new hash next to the current one before it replaces the file, and
drops the old one after, so an interrupted write leaves a file that is accepted: the old
content or the new.

Stages that write take the folder's lock, :func:`run_lock` (re-entrant within a process,
so that a stage can call others); a second process is refused with the holder's pid. The
lock is an advisory ``flock`` on ``.lock`` in the folder, which the system releases when
its holder dies: a lock file left by a killed process is taken over.
"""

from stlsynth.rundir.artifacts import ARRAYS, stage_of, summaries
from stlsynth.rundir.layout import RunDir
from stlsynth.rundir.ledger import (
    LEDGER,
    read_artifact,
    read_json_artifact,
    read_npz_artifact,
    verify_artifact,
    write_artifact,
    write_json_artifact,
    write_npz_artifact,
)
from stlsynth.rundir.lock import LOCK, locked, run_lock

__all__ = [
    "ARRAYS",
    "LEDGER",
    "LOCK",
    "RunDir",
    "locked",
    "read_artifact",
    "read_json_artifact",
    "read_npz_artifact",
    "run_lock",
    "stage_of",
    "summaries",
    "verify_artifact",
    "write_artifact",
    "write_json_artifact",
    "write_npz_artifact",
]
