"""Training: the classifier (Algorithm 2), the per-cluster split (Algorithm 3) and the RNN
controllers by backpropagation through time (Algorithm 4), with resumable checkpoints.

One concern a module: :mod:`~stlsynth.training.log` (the log; the options are in
:mod:`stlsynth.options`),
:mod:`~stlsynth.training.device` (the device, the C++ compiler, the torch threads),
:mod:`~stlsynth.training.kernel` (the compiled rollout), :mod:`~stlsynth.training.loop`
(the epoch loop: resume, rollback, the best epoch, the learning-rate schedule),
:mod:`~stlsynth.training.checkpointing` (the checkpoint and the files beside it),
:mod:`~stlsynth.training.classifier` (:func:`fit_classifier`, :func:`split_by_cluster`),
:mod:`~stlsynth.training.controller` (:func:`fit_controller`) and
:mod:`~stlsynth.training.imitation` (the imitation of optimal trajectories). Every public
name is re-exported here; the names the modules share among themselves only
(``Checkpointing``, ``BestEpoch``, ``train_epochs``, ...) are not.

Not to be confused with :mod:`stlsynth.stages.training`, the stages' controller jobs.
"""

from stlsynth.training.checkpointing import best_epoch_path, demonstrations_path
from stlsynth.training.classifier import fit_classifier, split_by_cluster
from stlsynth.training.controller import fit_controller
from stlsynth.training.device import (
    check_compiler,
    check_device,
    compiles_rollout,
    cpp_compiler,
    torch_threads,
    training_device,
)
from stlsynth.training.imitation import (
    Demonstrations,
    imitation_loss,
    imitation_weight,
    relabel,
    require_demonstrations,
)
from stlsynth.training.kernel import rollout_kernel
from stlsynth.training.log import (
    MAX_ROLLBACKS,
    SCORED_INSTANCES,
    EpochLog,
    TrainLog,
)
from stlsynth.training.loop import lr_scale

__all__ = [
    "MAX_ROLLBACKS",
    "SCORED_INSTANCES",
    "Demonstrations",
    "EpochLog",
    "TrainLog",
    "best_epoch_path",
    "check_compiler",
    "check_device",
    "compiles_rollout",
    "cpp_compiler",
    "demonstrations_path",
    "fit_classifier",
    "fit_controller",
    "imitation_loss",
    "imitation_weight",
    "lr_scale",
    "relabel",
    "require_demonstrations",
    "rollout_kernel",
    "split_by_cluster",
    "torch_threads",
    "training_device",
]
