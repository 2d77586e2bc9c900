"""Dynamics-learning methods behind one interface (base.py) and a registry
(registry.py): `get(name)` gives a method's class, importing its module on
first use."""

from transdyn.methods.base import Method, no_change_prediction
from transdyn.methods.registry import (BUILTIN, REGISTRY, Builtin, Support, constructor_hyperparameters, get,
                                       hyperparameters, names, register, support)

__all__ = ["BUILTIN", "REGISTRY", "Builtin", "Method", "Support", "constructor_hyperparameters", "get",
           "hyperparameters", "names", "no_change_prediction", "register", "support"]
