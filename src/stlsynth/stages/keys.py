"""The stages' cache keys, along the chain that the stages of the pipeline declare (their
``sections`` and ``part``, :class:`~stlsynth.stages.base.Stage`)."""

from __future__ import annotations

from stlsynth.config import ExperimentConfig, KeyStep, chained_key

__all__ = ["key_steps", "stage_key"]


def key_steps() -> tuple[KeyStep, ...]:
    """Every link of the chain of cache keys, in the order the stages run."""
    from stlsynth.stages import PIPELINE  # the stage modules import this one

    return tuple(step for stage in PIPELINE for step in stage.key_steps())


def stage_key(config: ExperimentConfig, stage: str) -> str:
    """The cache key of ``stage``'s results under ``config``: a hash of every field that
    determines them (:func:`stlsynth.config.chained_key` along :func:`key_steps`).

    Parameters
    ----------
    config
        The configuration.
    stage
        A stage of the pipeline, or a part of one keyed on its own (``"solve_shard"``,
        ``"refine_round"``).

    Raises
    ------
    ValueError
        For a name that is neither.
    """
    return chained_key(config, key_steps(), stage)
