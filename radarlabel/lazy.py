"""The one way a CLI path defers a heavy import (torch, open3d, rerun and the modules of ours
that pull them in), so that `radarlabel --help` and light commands start in well under a second.

Library modules import everything at the top of the file. A command module instead writes, at its
top, `train = lazy_import("detector.train")`: the module is found now (a typo fails at once) and
executed on first attribute access. tests/test_layers.py reads these calls as imports.
"""
from __future__ import annotations

import importlib.util
import sys
from types import ModuleType

__all__ = ["lazy_import"]


def lazy_import(name: str) -> ModuleType:
    """The module `name`, loaded on its first attribute access (importlib.util.LazyLoader)."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.find_spec(name)
    if spec is None or spec.loader is None:
        raise ModuleNotFoundError(f"no module named {name!r}", name=name)
    loader = importlib.util.LazyLoader(spec.loader)
    spec.loader = loader
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    loader.exec_module(module)
    return module
