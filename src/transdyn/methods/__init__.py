"""Dynamics-learning methods behind one interface (base.py) and a registry
(registry.py): `get(name)` gives a method's class; each public module of
this package registers its methods when imported."""

from transdyn.methods.base import Method, no_change_prediction
from transdyn.methods.registry import (FAMILIES, REGISTRY, Support, constructor_hyperparameters, family, get,
                                       hyperparameters, import_builtins, inherit, is_registered, names,
                                       own_hyperparameters, register, support)

__all__ = ["FAMILIES", "REGISTRY", "Method", "Support", "constructor_hyperparameters", "family", "get",
           "hyperparameters", "import_builtins", "inherit", "is_registered", "names", "no_change_prediction",
           "own_hyperparameters", "register", "support"]
