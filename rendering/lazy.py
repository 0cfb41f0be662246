"""Package faces that load on first use: ``latticecad --help`` should not import every stage to print a page.

A package's ``__init__`` lists its public names and where each is defined;
:func:`lazy_face` gives it ``__all__`` and the module ``__getattr__`` and ``__dir__`` (PEP 562)
that import the defining module when a name is first asked for.
"""

from __future__ import annotations

import importlib
from typing import Callable

__all__ = ["lazy_face"]


def lazy_face(package: str, face: dict[str, str]) -> tuple[list[str], Callable, Callable]:
    """``(__all__, __getattr__, __dir__)`` for ``package`` whose public names are defined as ``face`` says.

    ``face`` maps each public name, in the face's order, to the submodule that defines it; a name
    that maps to itself is that submodule. A function must not share its submodule's name
    (importing the submodule would set the package attribute to the module).
    """
    import sys

    def __getattr__(name: str):
        module = face.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        loaded = importlib.import_module(f".{module}", package)
        value = loaded if module == name else getattr(loaded, name)
        setattr(sys.modules[package], name, value)  # once loaded, a plain attribute
        return value

    def __dir__() -> list[str]:
        return sorted(set(vars(sys.modules[package])) | set(face))

    return list(face), __getattr__, __dir__
