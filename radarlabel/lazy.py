"""The one way a CLI path defers a heavy import (torch, open3d, rerun and the modules of ours
that pull them in), so that `radarlabel --help` and light commands start in well under a second.

Library modules import everything at the top of the file. A command module instead writes, at its
top, `train = lazy_import("detector.train")`: the module is found now (a typo fails at once) and
imported on first attribute access. tests/test_layers.py reads these calls as imports.

The stand-in is a module object of its own, not an entry in sys.modules (importlib.util.LazyLoader
would put one there): anything that walks sys.modules, as `inspect.getmodule` does while torch
loads, would otherwise set off the deferred imports in the middle of another import.
"""
from __future__ import annotations

import importlib
import importlib.util
import sys
from types import ModuleType
from typing import Any

__all__ = ["lazy_import"]


class _Deferred(ModuleType):
    """Stands for module `__name__`; every attribute is read from the real module, imported once."""

    def __getattr__(self, attr: str) -> Any:
        if attr.startswith("__") and attr.endswith("__"):   # copy, pickle and inspect probe these
            raise AttributeError(attr)
        return getattr(importlib.import_module(self.__name__), attr)


def lazy_import(name: str) -> ModuleType:
    """The module `name`, imported on its first attribute access."""
    if name in sys.modules:
        return sys.modules[name]
    if importlib.util.find_spec(name) is None:
        raise ModuleNotFoundError(f"no module named {name!r}", name=name)
    return _Deferred(name)
