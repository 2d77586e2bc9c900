"""Dynamics-learning methods behind one interface (see base.py) and a registry.

Built-in methods are imported on first use (`get`), so a job that trains or
evaluates the linear model never pays for importing torch or TensorFlow;
`all_methods()` imports every one (the config validation needs their support
declarations).
"""

import importlib

from transdyn.methods.base import REGISTRY, Method, Support, no_change_prediction, register

#: registry name -> module that registers it
BUILTIN = {
    "linear": "transdyn.methods.linear",
    "linear-sgd": "transdyn.methods.linear",
    "nn": "transdyn.methods.nn",
    "svgp": "transdyn.methods.svgp",
    "eql": "transdyn.methods.eql",
    "sysid-cad": "transdyn.methods.sysid",
    "sysid-ls": "transdyn.methods.sysid",
    "sysid-lmi": "transdyn.methods.sysid",
}


def get(name: str) -> type[Method]:
    """The registered class of method `name`, importing its module if needed."""
    if name not in REGISTRY and name in BUILTIN:
        importlib.import_module(BUILTIN[name])
    try:
        return REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown method {name!r}; registered: {sorted(set(REGISTRY) | set(BUILTIN))}") from None


def all_methods() -> dict[str, type[Method]]:
    """Every method: the built-ins (imported now) and any registered so far."""
    for module in sorted(set(BUILTIN.values())):
        importlib.import_module(module)
    return dict(REGISTRY)


__all__ = ["BUILTIN", "REGISTRY", "Method", "Support", "all_methods", "get", "no_change_prediction", "register"]
