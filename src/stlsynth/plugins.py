"""Classes of the user's, named by import path: ``"package.module:Class"``.

A configuration names a controller class (``[train] controller_class``) or a scenario class
(``[scenario] name``) this way; :func:`concrete_class` imports it and checks that it is a
concrete subclass of what the configuration expects.
"""

from __future__ import annotations

import importlib

__all__ = ["concrete_class"]


def concrete_class(path: str, base: type) -> type:
    """The class that ``"package.module:Class"`` names, a concrete subclass of ``base``.

    Raises
    ------
    ValueError
        One line saying what is wrong: a module that cannot be imported, a missing
        attribute, an object that is not a ``base`` class, or an abstract one.
    """
    module_name, _, attribute = path.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ValueError(f"cannot import module {module_name!r} ({exc})") from None
    target = getattr(module, attribute, None)
    if target is None:
        raise ValueError(f"module {module_name!r} has no attribute {attribute!r}")
    if not (isinstance(target, type) and issubclass(target, base)):
        raise ValueError(f"{path!r} is not a {base.__name__} class")
    if getattr(target, "__abstractmethods__", None):
        missing = ", ".join(sorted(target.__abstractmethods__))
        raise ValueError(f"{path!r} is abstract (it does not define {missing})")
    return target
