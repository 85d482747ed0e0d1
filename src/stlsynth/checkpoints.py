"""Model files: a module's weights (and an optimiser's state) as a verified safetensors file.

A file written by :func:`save_module` is a safetensors file (no pickle anywhere) holding the
tensors ``model.<key>`` (the module's state dict) and ``optim.<parameter>.<key>`` (the
optimiser's state, when one is saved), and three metadata entries in its JSON header:

``architecture``
    JSON of the module's ``architecture()``: its ``kind`` (a class registered in
    :data:`stlsynth.models.KINDS`) and the arguments that rebuild it.
``meta``
    JSON of the caller's metadata (epoch, training log, configuration hash, ...).
``sha256``
    The hex digest of :func:`content_digest` of the two entries above and the tensors.

:func:`load_module` trusts nothing it has not checked: the file's structure, the digest, the
kind, and that the architecture has exactly the tensors the file holds, each with its shape
and dtype. Any mismatch raises a one-line :class:`~stlsynth.errors.StlsynthError` naming the
file and what is wrong.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as load_tensors
from safetensors.torch import save as save_tensors

from stlsynth.errors import StlsynthError
from stlsynth.io import atomic_write_bytes
from stlsynth.models import KINDS, Model

__all__ = [
    "KINDS",
    "checkpoint_meta",
    "content_digest",
    "load_module",
    "restore_optimizer",
    "save_module",
]

_FORMAT = b"stlsynth checkpoint v1"
_MAX_HEADER = 100_000_000  # the safetensors limit on the JSON header's size
_ENTRIES = ("architecture", "meta")


def _field(h: Any, data: bytes | memoryview) -> None:
    h.update(len(data).to_bytes(8, "little"))
    h.update(data)


def content_digest(architecture: str, meta: str, tensors: dict[str, torch.Tensor]) -> str:
    """The sha256 that a model file records of its contents.

    The digest covers a sequence of fields, each its length (8 bytes, little-endian) then
    its bytes: ``b"stlsynth checkpoint v1"``, the ``architecture`` and ``meta`` JSON text
    (UTF-8), then for every tensor in the order of the names: the name, the dtype (e.g.
    ``float32``), the shape as JSON (e.g. ``[2, 8]``) and the values' bytes in row-major
    order (the host's byte order, which is the file's on little-endian hosts).

    Parameters
    ----------
    architecture, meta
        The header entries, exactly as stored.
    tensors
        Name -> tensor, as stored.

    Returns
    -------
    str
        64 hex digits.
    """
    h = hashlib.sha256()
    for text in (_FORMAT, architecture.encode(), meta.encode()):
        _field(h, text)
    for name in sorted(tensors):
        t = tensors[name].detach().cpu().contiguous()
        _field(h, name.encode())
        _field(h, str(t.dtype).removeprefix("torch.").encode())
        _field(h, json.dumps(list(t.shape)).encode())
        _field(h, memoryview(t.reshape(-1).view(torch.uint8).numpy()))
    return h.hexdigest()


def _state_tensors(module: torch.nn.Module, optimizer: torch.optim.Optimizer | None) -> dict:
    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in module.state_dict().items()}
    if optimizer is not None:
        state = optimizer.state_dict()
        for pid, st in state["state"].items():
            for key, value in st.items():
                t = value if isinstance(value, torch.Tensor) else torch.tensor(value)
                tensors[f"optim.{pid}.{key}"] = t.detach().cpu().contiguous()
    return tensors


def save_module(
    path: str | Path,
    module: torch.nn.Module,
    meta: dict,
    optimizer: torch.optim.Optimizer | None = None,
) -> None:
    """Write a module's weights (and optimiser state) to a model file, atomically.

    Parameters
    ----------
    path
        The file; readers see the old one or the new one, whole.
    module
        A module with an ``architecture()`` method (a :class:`~stlsynth.models.Model`, of a
        kind in :data:`~stlsynth.models.KINDS`, for :func:`load_module` to rebuild it).
    meta
        JSON-serialisable metadata, returned by :func:`load_module` and
        :func:`checkpoint_meta`.
    optimizer
        Its state is saved beside the weights (see :func:`restore_optimizer`).
    """
    tensors = _state_tensors(module, optimizer)
    header = {"architecture": json.dumps(module.architecture()), "meta": json.dumps(meta)}
    header["sha256"] = content_digest(header["architecture"], header["meta"], tensors)
    atomic_write_bytes(Path(path), save_tensors(tensors, metadata=header))


def _parse_header(data: bytes, size: int) -> dict:
    """The JSON header of a safetensors file of ``size`` bytes that starts with ``data``.

    Raises ValueError saying what is wrong.
    """
    not_st = "not a model file written by stlsynth (not a safetensors file: {})"
    if len(data) < 8:
        raise ValueError(not_st.format(f"{size} bytes, too short for a header"))
    n = int.from_bytes(data[:8], "little")
    if n > _MAX_HEADER:
        raise ValueError(not_st.format(f"its first 8 bytes declare a header of {n} bytes"))
    if 8 + n > size:
        raise ValueError(f"truncated: {size} bytes, its header alone needs {8 + n}")
    try:
        header = json.loads(data[8 : 8 + n])
    except ValueError:
        raise ValueError(not_st.format("its header is not JSON")) from None
    if not isinstance(header, dict):
        raise ValueError(not_st.format("its header is not a JSON object"))
    return header


def _data_size(header: dict) -> int:
    """Bytes of tensor data the header describes (ValueError if its entries are malformed)."""
    ends = [0]
    for name, entry in header.items():
        offsets = entry.get("data_offsets") if isinstance(entry, dict) else None
        if name != "__metadata__" and not (
            isinstance(offsets, list) and len(offsets) == 2 and isinstance(offsets[1], int)
        ):
            raise ValueError(f"not a safetensors file: malformed tensor entry {name!r}")
        if name != "__metadata__":
            ends.append(offsets[1])
    return max(ends)


def _metadata(header: dict) -> dict:
    metadata = header.get("__metadata__")
    return metadata if isinstance(metadata, dict) else {}


def _stlsynth_entries(header: dict) -> tuple[str, str, str]:
    """The ``architecture``, ``meta`` and ``sha256`` entries (ValueError if missing)."""
    metadata = _metadata(header)
    for key in _ENTRIES:
        if not isinstance(metadata.get(key), str):
            raise ValueError(f"not a model file written by stlsynth (its header has no {key!r})")
    if not isinstance(metadata.get("sha256"), str):
        raise ValueError(
            "written without an integrity hash (by an older stlsynth), so it cannot be "
            "verified: delete it and train it again"
        )
    return metadata["architecture"], metadata["meta"], metadata["sha256"]


def checkpoint_meta(path: str | Path) -> dict:
    """The metadata of a model file, read from its header alone, unverified.

    Cheap, for following the progress of another process's training (it also reads files
    written before model files recorded a hash); use :func:`load_module` for anything that
    is trusted.

    Returns
    -------
    dict
        The ``meta`` given to :func:`save_module`; ``{}`` if the file does not exist or
        cannot be read (not yet written, being replaced, or not a model file).
    """
    path = Path(path)
    try:
        with path.open("rb") as f:
            size = path.stat().st_size
            head = f.read(8)
            n = int.from_bytes(head, "little") if len(head) == 8 else 0
            header = _parse_header(head + f.read(min(n, _MAX_HEADER)), size)
        meta = json.loads(_metadata(header)["meta"])
    except (OSError, ValueError, KeyError, TypeError):
        return {}
    return meta if isinstance(meta, dict) else {}


def _read_verified(path: Path) -> tuple[dict, dict, dict[str, torch.Tensor]]:
    """Architecture, metadata and tensors of a model file whose digest matches."""
    data = path.read_bytes()
    header = _parse_header(data, len(data))
    architecture, meta, digest = _stlsynth_entries(header)
    need = 8 + int.from_bytes(data[:8], "little") + _data_size(header)
    if need > len(data):
        raise ValueError(f"truncated: {len(data)} bytes, its header describes {need}")
    try:
        tensors = load_tensors(data)
    except SafetensorError as err:
        raise ValueError(f"not a safetensors file ({' '.join(str(err).split())})") from None
    actual = content_digest(architecture, meta, tensors)
    if actual != digest:
        raise ValueError(
            f"corrupt: the sha256 of its contents is {actual[:16]}..., "
            f"its header records {digest[:16]}..."
        )
    try:
        arch, info = json.loads(architecture), json.loads(meta)
    except ValueError:
        arch = info = None
    if not isinstance(arch, dict) or not isinstance(info, dict):
        raise ValueError("its architecture or meta is not a JSON object")
    return arch, info, tensors


def _build(arch: dict, kind: type[Model], device: str | None = None) -> Model:
    """The module that an architecture describes (``device="meta"``: no memory).

    Raises ValueError unless it names a registered subclass of ``kind`` that builds.
    """
    name = arch.get("kind")
    if not isinstance(name, str) or name not in KINDS:
        raise ValueError(f"holds an unknown kind of model {name!r} (known: {', '.join(KINDS)})")
    if not issubclass(KINDS[name], kind):
        raise ValueError(f"holds a {name}, not the {kind.__name__} expected")
    try:
        with torch.device(device) if device else contextlib.nullcontext():
            return kind.from_architecture(arch)
    except (TypeError, ValueError, RuntimeError, OverflowError, LookupError, AttributeError) as err:
        raise ValueError(f"its {name} architecture cannot be built ({err})") from None


def _check_tensors(probe: torch.nn.Module, tensors: dict[str, torch.Tensor]) -> None:
    """ValueError unless the tensors are exactly the module's state, shapes and dtypes."""
    want = {f"model.{k}": v for k, v in probe.state_dict().items()}
    have = {k: v for k, v in tensors.items() if not k.startswith("optim.")}
    problems = [f"missing {k}" for k in sorted(want.keys() - have.keys())]
    problems += [f"extra {k}" for k in sorted(have.keys() - want.keys())]
    for k in sorted(want.keys() & have.keys()):
        w, h = want[k], have[k]
        if w.shape != h.shape or w.dtype != h.dtype:
            problems.append(
                f"{k} is {h.dtype} {list(h.shape)}, the architecture needs {w.dtype} "
                f"{list(w.shape)}"
            )
    if problems:
        more = f"; and {len(problems) - 3} more" if len(problems) > 3 else ""
        raise ValueError(
            f"its architecture does not match its tensors: {'; '.join(problems[:3])}{more}"
        )


def load_module(path: str | Path, kind: type[Model] | None = None) -> tuple[Model, dict, dict]:
    """Rebuild a module from a model file written by :func:`save_module`, verified.

    Parameters
    ----------
    path
        The model file.
    kind
        The class expected: the file must hold an instance of it or of a subclass
        (:class:`~stlsynth.models.Controller`: any controller; ``Model``, or ``None``:
        any registered kind).

    Returns
    -------
    tuple
        The module, its metadata, and the optimiser tensors (``{"pid.key": tensor}``).

    Raises
    ------
    StlsynthError
        One line naming the file and what is wrong: it does not exist, is not a
        safetensors file, is truncated, has no integrity hash or one that differs from its
        contents, holds an unknown kind or one that is not a ``kind``, or its architecture
        does not match its tensors.
    TypeError
        If ``kind`` is not a model class.
    """
    kind = Model if kind is None else kind
    if not (isinstance(kind, type) and issubclass(kind, Model)):
        raise TypeError(
            f"kind must be a model class (stlsynth.models.Model or a subclass: "
            f"{', '.join(KINDS)}), got {kind!r}"
        )
    path = Path(path)
    if not path.is_file():
        what = "is not a file" if path.exists() else "does not exist"
        raise StlsynthError(f"model file {str(path)!r} {what}")
    try:
        arch, meta, tensors = _read_verified(path)
        tensors = _single_set_names(arch, tensors)
        _check_tensors(_build(arch, kind, "meta"), tensors)
        module = _build(arch, kind)
    except ValueError as err:
        raise StlsynthError(f"model file {str(path)!r}: {err}") from None
    try:
        module.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
    except RuntimeError as err:  # missing, unexpected or misshapen tensors
        first = str(err).strip().splitlines()[-1].strip()
        raise StlsynthError(
            f"model file {str(path)!r}: its tensors do not fit its architecture ({first})"
        ) from None
    optim = {k[6:]: v for k, v in tensors.items() if k.startswith("optim.")}
    return module, meta, optim


# The encoders of the environment's object sets, one per set, whose names model files
# written before object sets existed (one set, and no "environment" in the architecture)
# give without the set's number.
_PER_SET = {"norm_p": 2, "phi": 3, "nn_a": 3}


def _single_set_names(arch: dict, tensors: dict) -> dict:
    """``tensors`` with the names of a model file from before object sets upgraded."""
    if "environment" in arch or arch.get("kind") not in ("RNNController", "DeepSetsClassifier"):
        return tensors
    out = {}
    for name, tensor in tensors.items():
        parts = name.split(".")
        if parts[0] == "model" and _PER_SET.get(parts[1]) == len(parts) - 1:
            name = ".".join([*parts[:2], "0", *parts[2:]])
        out[name] = tensor
    return out


def _optimizer_state(optimizer: torch.optim.Optimizer, tensors: dict) -> dict:
    """``{parameter number: {key: tensor}}`` from ``{"pid.key": tensor}``, checked against
    the optimiser's parameters (ValueError saying what does not fit)."""
    params = [p for group in optimizer.param_groups for p in group["params"]]
    state: dict[int, dict] = {}
    for name, value in tensors.items():
        pid, _, key = name.partition(".")
        if not (pid.isascii() and pid.isdigit() and int(pid) < len(params) and key):
            raise ValueError(f"optimiser tensor {name!r} names no parameter of the model")
        shape = params[int(pid)].shape
        if value.dim() and value.shape != shape:
            raise ValueError(
                f"optimiser tensor {name!r} has shape {list(value.shape)}, "
                f"its parameter {list(shape)}"
            )
        state.setdefault(int(pid), {})[key] = value
    if len({frozenset(s) for s in state.values()}) > 1:
        raise ValueError("the optimiser state has other keys for some parameters than others")
    return state


def restore_optimizer(optimizer: torch.optim.Optimizer, tensors: dict, path: str | Path) -> None:
    """Load the optimiser tensors that :func:`load_module` returned into ``optimizer``.

    Parameters
    ----------
    optimizer
        An optimiser of the same kind, over the parameters of the module that was saved.
    tensors
        ``{"pid.key": tensor}``.
    path
        The model file they came from (named in errors).

    Raises
    ------
    StlsynthError
        If the tensors do not fit the optimiser's parameters.
    """
    try:
        new_state = _optimizer_state(optimizer, tensors)
    except ValueError as err:
        raise StlsynthError(f"model file {str(path)!r}: {err}") from None
    state = optimizer.state_dict()
    state["state"] = new_state
    optimizer.load_state_dict(state)
