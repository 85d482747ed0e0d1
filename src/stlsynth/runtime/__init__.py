"""A policy in a control loop, one control per call, with a live STL monitor and a backup
(:class:`Runtime`, its usage in :mod:`stlsynth.runtime.loop`); an exported policy run the
same way (:class:`OnnxRuntime`); and episodes flown step by step in a world of process
noise, actuator noise and moving obstacles (:func:`fly`, :func:`fly_open_loop`)."""

from stlsynth.runtime.flights import Flights, fly, fly_open_loop
from stlsynth.runtime.loop import SOLVER, Backup, Runtime, Switch
from stlsynth.runtime.onnx import OnnxRuntime
from stlsynth.runtime.world import ControlNoise, MovingObstacles, ProcessNoise

__all__ = [
    "SOLVER",
    "Backup",
    "ControlNoise",
    "Flights",
    "MovingObstacles",
    "OnnxRuntime",
    "ProcessNoise",
    "Runtime",
    "Switch",
    "fly",
    "fly_open_loop",
]
