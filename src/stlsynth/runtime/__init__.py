"""A policy in a control loop: one control per call, a live STL monitor, and a backup.

::

    ctl = Runtime(policy, scenario, environment, x0, backup=Backup())
    for k in range(scenario.horizon):
        u = ctl.step(x)              # the state measured now -> the control to apply
        x = plant(x, u)
        ctl.monitor.verdict()        # "satisfied" / "violated" / "undecided" so far
    ctl.finish(x)                    # the last state, for the monitor

Without a backup the controls are those of the batched closed-loop rollout
(:func:`stlsynth.models.rollout`) fed the same states. With one, the runtime predicts, on
the scenario's model, the active controller from the current state to the end of the
horizon, and judges the prediction by the monitor (the states so far, then the
prediction). While the measured states follow the prediction it is not made again. When
the prediction's robustness is at most ``Backup.margin`` the runtime predicts every
controller of the policy and switches at this step to the most robust, if that one is more
robust. If none passes the margin and ``Backup.solve_seconds`` is positive, it solves the
rest of the horizon with IPOPT (:class:`~stlsynth.trajopt.shrinking.ShrinkingHorizon`)
from the next step on, until a plan passes, warm-started from the best prediction, and
flies that plan if it predicts better. A controller switched to is first run over the
states measured so far, so it continues from the recurrent state of the trajectory
actually flown.
"""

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
