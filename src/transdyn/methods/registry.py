"""The method registry: which methods exist, where each built-in lives and
the (p, h, averaging) cells it supports; the hyper-parameters a method
accepts are its constructor's, as in scikit-learn.

Built-in methods are imported on first use (`get`), so a job that trains or
evaluates the linear model never pays for importing torch or TensorFlow. The
support declarations sit here, next to each module's name, and the
constructor's parameters are read from the module's source, so the config
validation (run at every Snakemake start) needs neither torch, TensorFlow
nor cvxpy; `register` hands the support declaration to the class. A leaf
of the methods package: base.py imports it, never the other way round.
"""

from __future__ import annotations

import ast
import functools
import importlib
import importlib.util
import inspect
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

#: name -> the registered class (a Method subclass), filled by `register`
REGISTRY: dict[str, type] = {}


@dataclass(frozen=True)
class Support:
    """The cells a method can be run at: allowed p, h and averaging (None = any)."""

    horizons: tuple[int, ...] | None = None
    histories: tuple[int, ...] | None = None
    averaging: tuple[bool, ...] = (False, True)

    def allows(self, horizon: int, history: int, averaging: bool) -> bool:
        return (
            (self.horizons is None or horizon in self.horizons)
            and (self.histories is None or history in self.histories)
            and averaging in self.averaging
        )


def register(name: str):
    """Class decorator: add a method to the registry under `name`."""

    def add(cls):
        if name in REGISTRY:
            raise ValueError(f"method {name!r} is registered twice")
        if name in BUILTIN:
            declared = BUILTIN[name].support
            if "support" in vars(cls) and cls.support != declared:
                raise ValueError(f"method {name!r}: class declares {cls.support}, BUILTIN {declared}")
            cls.support = declared
        cls.name = name
        REGISTRY[name] = cls
        return cls

    return add


class Builtin(NamedTuple):
    module: str        # imported by `get` on first use; it registers the class
    support: Support   # the (p, h, averaging) cells the method can run at


#: system identification: history 1 only (the model takes one state), no
#: averaging (it needs every torque), no p = 1000 (forward integration too
#: costly, as in the paper)
SYSID = Support(horizons=(1, 10, 100), histories=(1,), averaging=(False,))

#: registry name -> where it lives and what it supports; its hyper-parameters
#: are its constructor's (read from the module's source, `hyperparameters`)
BUILTIN = {
    "linear": Builtin("transdyn.methods.linear", Support()),
    "linear-sgd": Builtin("transdyn.methods.linear", Support()),
    "nn": Builtin("transdyn.methods.nn", Support()),
    "nn-ensemble": Builtin("transdyn.methods.nn", Support()),
    "svgp": Builtin("transdyn.methods.svgp", Support()),
    "eql": Builtin("transdyn.methods.eql", Support(averaging=(True,))),   # the paper's EQL averages
    "sysid-cad": Builtin("transdyn.methods.sysid", SYSID),
    "sysid-ls": Builtin("transdyn.methods.sysid", SYSID),
    "sysid-lmi": Builtin("transdyn.methods.sysid", SYSID),
}


def names() -> list[str]:
    """Every method name: the built-ins and any registered at run time."""
    return sorted(set(BUILTIN) | set(REGISTRY))


def _unknown(name: str) -> KeyError:
    return KeyError(f"unknown method {name!r}; registered: {names()}")


def get(name: str) -> type:
    """The registered class of method `name`, importing its module if needed."""
    if name not in REGISTRY and name in BUILTIN:
        importlib.import_module(BUILTIN[name].module)
    try:
        return REGISTRY[name]
    except KeyError:
        raise _unknown(name) from None


def support(name: str) -> Support:
    """The cells method `name` supports, without importing a built-in's module."""
    if name in REGISTRY:
        return REGISTRY[name].support
    if name in BUILTIN:
        return BUILTIN[name].support
    raise _unknown(name)


def constructor_hyperparameters(cls: type) -> frozenset[str] | None:
    """The keyword arguments cls's constructor accepts, seed aside; None when it
    takes any (**kwargs, as Method's own constructor does)."""
    parameters = list(inspect.signature(cls.__init__).parameters.values())[1:]  # drop self
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters):
        return None
    kinds = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    return frozenset(p.name for p in parameters if p.kind in kinds and p.name != "seed")


def _registered_under(node: ast.ClassDef, name: str) -> bool:
    """Is the class decorated @register(name)?"""
    return any(isinstance(d, ast.Call) and getattr(d.func, "id", getattr(d.func, "attr", None)) == "register"
               and d.args and isinstance(d.args[0], ast.Constant) and d.args[0].value == name
               for d in node.decorator_list)


@functools.lru_cache(maxsize=None)
def declared_hyperparameters(name: str) -> frozenset[str] | None:
    """A built-in's hyper-parameters, its constructor's keyword arguments
    (seed aside), read from the module's source: the config check runs at
    every Snakemake start and must not import torch, TensorFlow or cvxpy.
    None where the constructor takes **kwargs or the class is not found."""
    origin = importlib.util.find_spec(BUILTIN[name].module).origin
    for node in ast.walk(ast.parse(Path(origin).read_text(encoding="utf-8"))):
        if isinstance(node, ast.ClassDef) and _registered_under(node, name):
            init = next((f for f in node.body if isinstance(f, ast.FunctionDef) and f.name == "__init__"), None)
            if init is None or init.args.kwarg is not None:
                return None
            arguments = [a.arg for a in init.args.args[1:] + init.args.kwonlyargs]
            return frozenset(a for a in arguments if a != "seed")
    return None


def hyperparameters(name: str) -> frozenset[str] | None:
    """The hyper-parameter names method `name` accepts, without importing a
    built-in's module: its constructor's parameters, read from the source
    for a built-in, from the signature for a class registered at run time;
    None when it accepts any."""
    if name in REGISTRY and name not in BUILTIN:
        return constructor_hyperparameters(REGISTRY[name])
    if name in BUILTIN:
        return declared_hyperparameters(name)
    raise _unknown(name)
