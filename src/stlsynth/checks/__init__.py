"""Contract checks that users run on their own pieces, as scikit-learn's ``check_estimator``.

Three checks, each raising :class:`~stlsynth.errors.CheckError` with one line that names
the contract and the part that fails, and returning what it checked (a few lines):

- :func:`check_system`: a :class:`~stlsynth.systems.System`. Its sizes and control bounds
  (``u_min < u_max``); :meth:`~stlsynth.systems.System.step` on random batches keeps the
  shapes (B, n_x) and the dtype (float32 in, float32 out), is finite and differentiable;
  :meth:`~stlsynth.systems.System.step_casadi` agrees with it within float64 rounding
  (the message names the state component that differs, by its ``state_names``);
  :meth:`~stlsynth.systems.System.clip` keeps controls inside the bounds.
- :func:`check_scenario`: a :class:`~stlsynth.scenarios.Scenario`. Its system first;
  then the sampler (``instances(seed, stage, range(n))``: x0 (n, n_x), params (n, N_rows,
  width) as ``params_shape()`` says, finite, the same for the same seed); its
  ``environment()`` describes those rows and width; the specification builds over batched,
  single and CasADi parameters, and :func:`stlsynth.stl.to_casadi` agrees with
  :func:`stlsynth.stl.robustness` on trajectories of random controls, in exact and smooth
  semantics (the message names the first predicate that differs); ``control_cost`` agrees
  with ``control_cost_casadi``; the initial guesses have the shape (T, n_u).
- :func:`check_controller`: a :class:`~stlsynth.models.Controller` class. It is registered
  in :data:`stlsynth.models.KINDS`; ``for_system`` builds one for a small built-in task
  (or a scenario given); ``initial_state`` and ``step`` keep the shapes; its controls stay
  inside the system's bounds, also from far-away states; ``architecture()`` is JSON with
  its ``kind``; a save and load through :mod:`stlsynth.checkpoints` gives the same
  controls; gradients reach every parameter through :func:`stlsynth.models.rollout`.

On the command line, ``stlsynth check-scenario NAME`` runs :func:`check_scenario` on a
built-in configuration's scenario, a TOML configuration's, or a class
``package.module:Class``.

Examples
--------
>>> from stlsynth.checks import check_system
>>> from stlsynth.systems import Unicycle
>>> print(check_system(Unicycle())[0])
Unicycle: n_x = 3, n_u = 2, bounds [0, -5] .. [10, 5]
"""

from stlsynth.checks._controllers import DEFAULT_TASK, check_controller
from stlsynth.checks._scenarios import check_scenario
from stlsynth.checks._systems import check_system
from stlsynth.errors import CheckError

__all__ = ["DEFAULT_TASK", "CheckError", "check_controller", "check_scenario", "check_system"]
