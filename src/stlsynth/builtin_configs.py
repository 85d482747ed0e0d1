"""The experiment configurations shipped inside the package, found by name.

The files live in the package's ``configs`` folder (the repository's ``configs/`` is the same
folder), so an installed stlsynth runs its built-in experiments outside a clone: ``quick`` is
the default experiment, ``paper`` the paper's sizes, and so on.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from stlsynth.errors import ConfigError

__all__ = ["DEFAULT", "config_names", "config_path", "config_summary", "resolve_config"]

DEFAULT = "quick"
"""The name of the default experiment."""


def _folder() -> Path:
    return Path(str(resources.files("stlsynth") / "configs"))


def config_names() -> list[str]:
    """The names of the built-in configurations, sorted."""
    return sorted(p.stem for p in _folder().glob("*.toml"))


def config_path(name: str) -> Path:
    """The file of the built-in configuration ``name``.

    Raises
    ------
    ConfigError
        When no built-in configuration has that name (the message lists the known ones).
    """
    path = _folder() / f"{name}.toml"
    if not path.is_file():
        raise ConfigError(
            f"{name!r} is neither a configuration file nor a built-in configuration "
            f"(built-in: {', '.join(config_names())})"
        )
    return path


def config_summary(name: str) -> str:
    """The first sentence of the leading comment of the built-in configuration ``name``."""
    words = []
    for line in config_path(name).read_text(encoding="utf-8").splitlines():
        if not line.startswith("#"):
            break
        words.append(line.lstrip("#").strip())
    text = " ".join(words)
    end = text.find(". ")
    return text if end < 0 else text[: end + 1]


def resolve_config(value: str | Path | None) -> Path:
    """The configuration file that ``value`` names.

    Parameters
    ----------
    value
        A path to an existing file; else the name of a built-in configuration (``"quick"``,
        with or without ``.toml``); ``None`` means the default experiment.

    Raises
    ------
    ConfigError
        When ``value`` names a directory, a file that does not exist, or no built-in
        configuration.
    """
    if value is None:
        return config_path(DEFAULT)
    path = Path(value)
    if path.is_file():
        return path
    named = path.parent == Path(".") and path.suffix in ("", ".toml")
    if named and path.stem in config_names():
        return config_path(path.stem)
    if path.is_dir():
        raise ConfigError(f"config file {str(path)!r} is a directory, not a file")
    if named:
        return config_path(path.stem)
    raise ConfigError(f"config file {str(path)!r} does not exist")
