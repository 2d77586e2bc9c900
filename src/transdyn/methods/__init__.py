"""Dynamics-learning methods behind one interface (see base.py) and a registry.

Importing this package registers every built-in method. Heavy frameworks
(torch, TensorFlow, cvxpy) are imported inside the modules that need them.
"""

from transdyn.methods.base import REGISTRY, Method, Support, get, no_change_prediction, register

__all__ = ["REGISTRY", "Method", "Support", "get", "no_change_prediction", "register"]

# Built-in methods register themselves on import.
from transdyn.methods import linear  # noqa: E402,F401
from transdyn.methods import sysid  # noqa: E402,F401
from transdyn.methods import eql, nn  # noqa: E402,F401
