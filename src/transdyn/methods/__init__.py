"""Dynamics-learning methods behind one interface (see base.py) and a registry.

Built-in methods are imported on first use (`get`), so a job that trains or
evaluates the linear model never pays for importing torch or TensorFlow. The
settings each built-in supports are declared here, next to its module, so the
config validation (run at every Snakemake start) reads them without importing
torch, TensorFlow or cvxpy; `register` hands the declaration to the class.
"""

import importlib
from typing import NamedTuple

from transdyn.methods.base import REGISTRY, Method, Support, no_change_prediction, register


class Builtin(NamedTuple):
    module: str        # imported by `get` on first use; it registers the class
    support: Support   # the (p, h, averaging) settings the method can run at


#: system identification: history 1 only (the model takes one state), no
#: averaging (it needs every torque), no p = 1000 (forward integration too
#: costly, as in the paper)
SYSID = Support(horizons=(1, 10, 100), histories=(1,), averaging=(False,))

#: registry name -> where it lives and what it supports
BUILTIN = {
    "linear": Builtin("transdyn.methods.linear", Support()),
    "linear-sgd": Builtin("transdyn.methods.linear", Support()),
    "nn": Builtin("transdyn.methods.nn", Support()),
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


def get(name: str) -> type[Method]:
    """The registered class of method `name`, importing its module if needed."""
    if name not in REGISTRY and name in BUILTIN:
        importlib.import_module(BUILTIN[name].module)
    try:
        return REGISTRY[name]
    except KeyError:
        raise _unknown(name) from None


def support(name: str) -> Support:
    """The settings method `name` supports, without importing a built-in's module."""
    if name in REGISTRY:
        return REGISTRY[name].support
    if name in BUILTIN:
        return BUILTIN[name].support
    raise _unknown(name)


__all__ = ["BUILTIN", "REGISTRY", "Builtin", "Method", "Support", "get", "names",
           "no_change_prediction", "register", "support"]
