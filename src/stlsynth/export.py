"""Controllers a robot can run: a policy as one ONNX model that needs only onnxruntime.

The model computes one control step of the whole policy (:class:`PolicyStep`)::

    u, state = model(x, environment, state)      # every control period

with ``state`` all zeros before the first step, whose ``x`` is the initial state: that step
runs the classifier on ``(x0, environment)`` and remembers its choice, so the classifier,
every controller and their environment encodings are all inside the one graph. Inputs and
outputs (float32; ``B`` instances at once, any ``B``):

- ``x`` (B, n_x): the current state;
- ``environment`` (B, N_rows, width): the instance's parameters (its obstacles), the same
  at every step;
- ``state`` (B, state_size): the recurrent state, zeros at the first step;
- ``u`` (B, n_u): the control; ``new_state`` (B, state_size): the next recurrent state.

The file's metadata (``metadata_props``) holds what a deployment needs to know: the
specification, horizon, control bounds, system, state size, stlsynth version and the
configuration hash of the run the policy came from (:func:`read_metadata`).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from stlsynth.errors import StlsynthError
from stlsynth.models import ClassifierSwitch, Controller, Policy, SinglePolicy

if TYPE_CHECKING:
    from stlsynth.scenarios import Scenario

__all__ = [
    "PolicyStep",
    "check_scenario",
    "export_policy",
    "read_metadata",
    "scenario_fingerprint",
    "to_onnx",
]

INPUTS = ("x", "environment", "state")
OUTPUTS = ("u", "new_state")


class PolicyStep(nn.Module):
    """One control step of a :class:`~stlsynth.models.SinglePolicy` or
    :class:`~stlsynth.models.ClassifierSwitch` as a function of ``(x, environment, state)``.

    The recurrent ``state`` (B, :attr:`state_size`) packs, in order: a flag that the first
    step is done, the one-hot choice of controller, and every controller's own recurrent
    state flattened. Every controller steps at every step (so the graph has no branches);
    the control is the chosen one's, exactly.

    Parameters
    ----------
    policy
        The policy; a :class:`~stlsynth.models.SimulateSelect` is refused (``TypeError``):
        it picks a controller by simulating the system, which the exported model cannot.
    n_x, n_param
        State size and parameters per obstacle of the instances it will see.
    """

    def __init__(self, policy: Policy, n_x: int, n_param: int):
        super().__init__()
        if isinstance(policy, SinglePolicy):
            controllers, classifier = [policy.controller], None
        elif isinstance(policy, ClassifierSwitch):
            controllers, classifier = list(policy.controllers), policy.classifier
        else:
            raise TypeError(
                f"a {type(policy).__name__} cannot be exported: only a SinglePolicy or a "
                "ClassifierSwitch picks its controller without simulating the system"
            )
        self.controllers = nn.ModuleList(controllers)
        self.classifier = classifier
        self.n_x, self.n_param = n_x, n_param
        self.shapes = [_state_shapes(c, n_x, n_param) for c in controllers]
        sizes = [sum(_numel(s) for s in shapes) for shapes in self.shapes]
        self.state_size = 1 + len(controllers) + sum(sizes)

    def initial_state(self, batch: int) -> Tensor:
        """The state before the first step: zeros (batch, :attr:`state_size`)."""
        return torch.zeros(batch, self.state_size)

    def forward(self, x: Tensor, environment: Tensor, state: Tensor) -> tuple[Tensor, Tensor]:
        """``u`` (B, n_u) and the next state (B, :attr:`state_size`)."""
        started = state[:, :1]
        k = len(self.controllers)
        choice = started * state[:, 1 : 1 + k] + (1 - started) * self._choose(x, environment)
        offset, controls, states = 1 + k, [], []
        for controller, shapes in zip(self.controllers, self.shapes, strict=True):
            previous, offset = _unpack(state, offset, shapes)
            fresh = controller.initial_state(x, environment)
            mixed = tuple(_mix(started, p, f) for p, f in zip(previous, fresh, strict=True))
            u, new = controller.step(x, environment, mixed)
            controls.append(u)
            states.extend(s.flatten(1) for s in new)
        u = sum(choice[:, i : i + 1] * c for i, c in enumerate(controls))
        return u, torch.cat([torch.ones_like(started), choice, *states], 1)

    def _choose(self, x0: Tensor, environment: Tensor) -> Tensor:
        """The one-hot choice (B, K) at the first step."""
        if self.classifier is None:
            return x0.new_ones(x0.shape[0], 1)
        logits = self.classifier(x0, environment)
        return nn.functional.one_hot(logits.argmax(-1), logits.shape[-1]).to(x0.dtype)


def _state_shapes(controller: Controller, n_x: int, n_param: int) -> list[tuple[int, ...]]:
    """The shapes, less the batch axis, of the controller's recurrent state tensors."""
    with torch.no_grad():
        state = controller.initial_state(torch.zeros(1, n_x), torch.zeros(1, 1, n_param))
    return [tuple(s.shape[1:]) for s in state]


def _numel(shape: tuple[int, ...]) -> int:
    out = 1
    for n in shape:
        out *= n
    return out


def _unpack(state: Tensor, offset: int, shapes: list[tuple[int, ...]]) -> tuple[tuple, int]:
    parts = []
    for shape in shapes:
        n = _numel(shape)
        parts.append(state[:, offset : offset + n].reshape(-1, *shape))
        offset += n
    return tuple(parts), offset


def _mix(started: Tensor, previous: Tensor, fresh: Tensor) -> Tensor:
    """``previous`` once started, else ``fresh`` (``started`` is 0 or 1, so exactly)."""
    flag = started.reshape(-1, *([1] * (previous.ndim - 1)))
    return flag * previous + (1 - flag) * fresh


def to_onnx(
    policy: Policy,
    path: str | Path,
    *,
    n_x: int,
    n_param: int,
    n_rows: int | None = None,
    metadata: Mapping[str, Any] | None = None,
) -> Path:
    """Write ``policy`` as one ONNX model (see the module docstring for its inputs).

    Parameters
    ----------
    policy
        A :class:`~stlsynth.models.SinglePolicy` or :class:`~stlsynth.models.ClassifierSwitch`.
    path
        The ``.onnx`` file to write (replaced whole, or not at all).
    n_x, n_param
        State size and parameters per obstacle of the instances.
    n_rows
        The number of environment rows the model takes, where the policy needs exactly
        that many (several object sets); ``None``: any number (one set of objects).
    metadata
        Stored in the file's ``metadata_props`` beside ``state_size``, ``n_controllers``
        and the stlsynth version; values that are not strings are written as JSON.

    Returns
    -------
    Path
        ``path``.
    """
    onnx = _onnx()

    from stlsynth.io import atomic_write_bytes
    from stlsynth.version import __version__

    step = PolicyStep(policy, n_x, n_param).eval()
    rows = 3 if n_rows is None else n_rows
    example = (torch.zeros(2, n_x), torch.zeros(2, rows, n_param), step.initial_state(2))
    batch = torch.export.Dim("batch")
    environment = {0: batch} if n_rows is not None else {0: batch, 1: torch.export.Dim("n_obs")}
    dynamic = {"x": {0: batch}, "environment": environment, "state": {0: batch}}
    # The exporter reports its progress on stdout and warns about its own internals.
    with _quiet_exporter():
        program = torch.onnx.export(
            step, example, input_names=list(INPUTS), output_names=list(OUTPUTS),
            dynamic_shapes=dynamic, dynamo=True, verbose=False,
        )  # fmt: skip
    model = program.model_proto
    props = {"state_size": step.state_size, "n_controllers": len(step.controllers)}
    props |= {"stlsynth_version": __version__, "n_x": n_x, "n_param": n_param}
    props |= dict(metadata or {})
    props["graph_sha256"] = _digest(model)
    text = {k: v if isinstance(v, str) else json.dumps(v) for k, v in props.items()}
    onnx.helper.set_model_props(model, text)
    path = Path(path)
    atomic_write_bytes(path, model.SerializeToString())
    return path


def export_policy(
    policy: Policy,
    scenario: Scenario,
    path: str | Path,
    *,
    name: str,
    scenario_name: str,
    config_hash: str,
) -> Path:
    """Write a trained policy of ``scenario`` as ONNX (:func:`to_onnx`), with what a
    deployment needs to know of the scenario in its metadata.

    Parameters
    ----------
    policy
        A :class:`~stlsynth.models.SinglePolicy` or :class:`~stlsynth.models.ClassifierSwitch`
        trained for ``scenario``.
    scenario
        The scenario the policy controls: its state size, parameter width and, where the
        environment has several object sets, its fixed number of rows.
    path
        The ``.onnx`` file to write (replaced whole, or not at all).
    name, scenario_name, config_hash
        Stored as ``policy``, ``scenario`` (as the configuration names it) and
        ``config_hash`` (the cache key of the stage that trained the policy).

    Returns
    -------
    Path
        ``path``. Its metadata: ``policy``, ``scenario``, ``spec``, ``horizon``, ``system``,
        ``u_min``, ``u_max``, ``config_hash``, ``environment`` and ``scenario_fingerprint``,
        beside :func:`to_onnx`'s.
    """
    n_rows, n_param = scenario.params_shape()
    fixed = n_rows if len(scenario.environment().sets) > 1 else None
    system = scenario.system
    meta = {
        "policy": name,
        "scenario": scenario_name,
        "spec": scenario.spec_text(),
        "horizon": scenario.horizon,
        "system": type(system).__name__,
        "u_min": [float(v) for v in system.u_min],
        "u_max": [float(v) for v in system.u_max],
        "config_hash": config_hash,
        "environment": json.dumps(scenario.environment().describe()),
        "scenario_fingerprint": scenario_fingerprint(scenario),
    }
    return to_onnx(policy, path, n_x=system.n_x, n_param=n_param, n_rows=fixed, metadata=meta)


def _onnx() -> Any:
    """The ``onnx`` package, or one line saying how to install it."""
    try:
        import onnx
        import onnxscript  # noqa: F401 - the exporter's dependency, checked here
    except ImportError as exc:
        raise StlsynthError(
            f"ONNX export needs the packages of stlsynth's onnx extra ({exc.name} is missing): "
            "pip install 'stlsynth[onnx]'"
        ) from None
    return onnx


@contextlib.contextmanager
def _quiet_exporter():
    """Silence the exporter's progress lines, warnings and log records for one export."""
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            yield
    finally:
        logger.setLevel(level)


def read_metadata(path: str | Path) -> dict[str, str]:
    """The ``metadata_props`` of an ONNX file written by :func:`to_onnx`.

    Raises
    ------
    StlsynthError
        Naming the file, when it is not an ONNX model of stlsynth's.
    """
    onnx = _onnx()
    try:
        model = onnx.load(str(path), load_external_data=False)
    except Exception as exc:  # onnx raises protobuf's DecodeError and others
        raise StlsynthError(f"{path}: not an ONNX model ({type(exc).__name__})") from None
    props = {p.key: p.value for p in model.metadata_props}
    if "state_size" not in props:
        raise StlsynthError(f"{path}: an ONNX model without stlsynth's metadata")
    if "graph_sha256" not in props:
        raise StlsynthError(
            f"{path}: exported by an earlier stlsynth, without a digest of its graph to "
            "verify; export it again"
        )
    if props["graph_sha256"] != _digest(model):
        raise StlsynthError(
            f"{path}: its graph does not match the digest recorded at export (the file was "
            "changed since)"
        )
    return props


def check_scenario(metadata: Mapping[str, str], scenario: Scenario, path: Any = "") -> None:
    """Refuse an exported policy (its :func:`read_metadata`) made for another scenario.

    Raises
    ------
    StlsynthError
        Naming the first of the specification, horizon, state size, parameter width,
        environment schema or scenario options (:func:`scenario_fingerprint`) that differs.
    """
    wanted = {
        "spec": scenario.spec_text(),
        "horizon": str(scenario.horizon),
        "n_x": str(scenario.system.n_x),
        "n_param": str(scenario.params_shape()[1]),
        "environment": json.dumps(scenario.environment().describe()),
        "scenario_fingerprint": scenario_fingerprint(scenario),
    }
    for key, value in wanted.items():
        if key in metadata and metadata[key] != value:
            raise StlsynthError(
                f"{path}: exported for another scenario ({key} {metadata[key]!r}, the "
                f"scenario's is {value!r})"
            )


def scenario_fingerprint(scenario: Scenario) -> str:
    """A short digest of a scenario's class and options (its dataclass ``repr``): two
    scenarios with the same fingerprint pose the same problems."""
    text = f"{type(scenario).__module__}.{type(scenario).__qualname__}:{scenario!r}"
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _digest(model: Any) -> str:
    """SHA-256 of the model's graph (its weights and operators), in hex."""
    return hashlib.sha256(model.graph.SerializeToString(deterministic=True)).hexdigest()
