"""Heavy libraries that load at their first use.

A method's module must be importable without torch (seconds per import):
the registry reads each built-in class, its support and its constructor's
signature, at every Snakemake start and in every job that parses the
workflow. `lazy_module("torch")` gives the module object at once and runs
its code at the first attribute access (importlib.util.LazyLoader), so the
module that holds it pays for torch only when it fits, predicts or loads.
"""

from __future__ import annotations

import importlib.util
import sys
import types


def lazy_module(name: str) -> types.ModuleType:
    """The top-level module `name`: the loaded one where it is, else one that
    loads at its first attribute access (a submodule is reached as an
    attribute, torch.nn, so that finding it does not load its package)."""
    if "." in name:
        raise ValueError(f"lazy_module({name!r}): a top-level module only (reach a submodule as an attribute)")
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.find_spec(name)
    if spec is None:
        raise ModuleNotFoundError(f"No module named {name!r}", name=name)
    spec.loader = importlib.util.LazyLoader(spec.loader)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def is_loaded(name: str) -> bool:
    """Is module `name` imported and its code run (not only lazily registered)?"""
    module = sys.modules.get(name)
    return module is not None and not isinstance(module, importlib.util._LazyModule)
