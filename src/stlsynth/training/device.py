"""Where a training runs and what it compiles with: the torch device a ``device`` option
names, the C++ compiler ``torch.compile`` needs on the CPU, and the torch threads.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import sys
from collections.abc import Iterator
from typing import TYPE_CHECKING

import torch

from stlsynth.validation import FieldError

if TYPE_CHECKING:
    from stlsynth.options import ControllerOptions

__all__ = [
    "check_compiler",
    "check_device",
    "compiles_rollout",
    "cpp_compiler",
    "torch_threads",
    "training_device",
]


@contextlib.contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run the block with ``n`` torch threads (``None``: unchanged), then restore them.

    The per-step tensors of controller training are small, so more threads than one
    seldom pay for their synchronisation.
    """
    if n is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def check_device(device: str, section: str) -> None:
    """Refuse ``device = "cuda"`` where torch sees no CUDA device.

    Raises
    ------
    FieldError
        Naming ``section.device``.
    """
    if device == "cuda" and not torch.cuda.is_available():
        problem = "is 'cuda' but torch sees no CUDA device here ('cpu', or 'auto': CUDA if any)"
        raise FieldError("device", problem, section, colon=True)


def _cpp_compiler_name() -> str:
    """The name :func:`cpp_compiler` looks for."""
    default = {"darwin": "clang++", "win32": "cl"}.get(sys.platform, "g++")
    return os.environ.get("CXX") or default


def cpp_compiler() -> str | None:
    """The path of the C++ compiler that ``torch.compile`` builds its CPU kernels with, as
    torch's inductor names it (the ``CXX`` environment variable, else ``g++``; ``clang++``
    on macOS, ``cl`` on Windows), or ``None`` where it is not installed."""
    return shutil.which(_cpp_compiler_name())


def check_compiler(options: ControllerOptions) -> None:
    """Refuse ``compile = true`` for training on the CPU where no C++ compiler is installed
    (:func:`cpp_compiler`), before any work: otherwise the first batch fails deep inside
    the compiler. ``device = "auto"`` is resolved on this machine; on CUDA, and with
    ``compile = "auto"`` (:func:`compiles_rollout`), nothing is checked.

    Raises
    ------
    FieldError
        Naming ``train.compile``.
    """
    on_cpu = training_device(options.device).type == "cpu"
    if options.compile is True and on_cpu and not cpp_compiler():
        problem = (
            f"is true, but compiling the rollout for the CPU needs a C++ compiler and "
            f"{_cpp_compiler_name()!r} (the CXX environment variable, or the default) is not "
            f"installed here; false trains the same values eagerly"
        )
        raise FieldError("compile", problem, "train", colon=True)


def compiles_rollout(options: ControllerOptions) -> bool:
    """Whether training with ``options`` on this machine compiles its rollout: with
    ``compile = true``, and with ``"auto"`` on CUDA or where a C++ compiler is installed
    (:func:`cpp_compiler`; a compiler that then fails to build the kernel leaves the
    training eager, see :func:`~stlsynth.training.rollout_kernel`)."""
    if options.compile == "auto":
        return training_device(options.device).type == "cuda" or cpp_compiler() is not None
    return bool(options.compile)


def training_device(device: str) -> torch.device:
    """The torch device that a ``device`` option names: ``"auto"`` is CUDA where torch sees
    a CUDA device and the CPU elsewhere."""
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(device)
