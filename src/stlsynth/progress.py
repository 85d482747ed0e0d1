"""Progress reporting: library code reports to a :class:`Progress`; the CLI shows a bar."""

from __future__ import annotations

from typing import Any, Protocol

__all__ = ["NullProgress", "Progress", "TqdmProgress"]


class Progress(Protocol):
    """Receives progress of a long job: ``update(done, total, **info)`` after each unit."""

    def update(self, done: int, total: int, **info: Any) -> None:
        """``done`` of ``total`` units finished; ``info`` are figures to show."""


class NullProgress:
    """Reports nothing (the library's default)."""

    def update(self, done: int, total: int, **info: Any) -> None:
        """Ignore the update."""


class TqdmProgress:
    """A tqdm bar on stderr: rate, ETA, and the ``info`` figures as a postfix.

    Parameters
    ----------
    desc
        Label of the bar.
    unit
        Name of a unit (``"solved"`` shows ``solved/s``).
    """

    def __init__(self, desc: str, unit: str = "it"):
        self.desc = desc
        self.unit = unit
        self._bar: Any = None

    def update(self, done: int, total: int, **info: Any) -> None:
        """Move the bar to ``done`` of ``total``."""
        from tqdm import tqdm

        if self._bar is None:
            self._bar = tqdm(total=total, desc=self.desc, unit=self.unit, initial=0)
        self._bar.total = total
        self._bar.update(done - self._bar.n)
        if info:
            self._bar.set_postfix(
                {k: f"{v:.3g}" if isinstance(v, float) else v for k, v in info.items()}
            )

    def close(self) -> None:
        """Finish the bar."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
