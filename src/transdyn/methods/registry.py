"""The method registry: which methods exist. A method is described in one
place, its class: its name (`@register("nn")`, the one line that registers
it), the (p, h, averaging) cells it supports (`support`), its family
(`family`: flexible or rigid, for claim d2 and the rotation; sysid;
"other" by default) and its hyper-parameters, its constructor's keyword
arguments (read from the signature, as scikit-learn does), defaulting to
another method's config entry where it names one (`hyperparameters_of`,
`inherit`).

The built-ins are the public modules of this package (names without a
leading underscore), imported on the first lookup: none of them imports
torch, TensorFlow or cvxpy before it fits, predicts or loads (core.lazy;
their heavy code lives in underscored modules), so the config validation
at every Snakemake start reads every class cheaply. A leaf of the methods
package at import time: base.py imports it, and it imports the method
modules only when asked.
"""

from __future__ import annotations

import functools
import importlib
import inspect
import pkgutil
from dataclasses import dataclass
from pathlib import Path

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
    """Class decorator: add a method to the registry under `name`, which
    becomes the class's `name`; its support, family and hyper-parameters are
    the class's own."""

    def add(cls):
        if name in REGISTRY:
            raise ValueError(f"method {name!r} is registered twice")
        if getattr(cls, "family", "other") not in FAMILIES:
            raise ValueError(f"method {name!r}: family {cls.family!r}, expected one of {', '.join(FAMILIES)}")
        cls.name = name
        REGISTRY[name] = cls
        return cls

    return add


#: the families a method can belong to (`Method.family`)
FAMILIES = ("flexible", "rigid", "sysid", "other")


@functools.cache
def import_builtins() -> tuple[str, ...]:
    """Import every public module of this package, which registers its
    methods; returns the modules' names."""
    package = Path(__file__).parent
    found = tuple(f"transdyn.methods.{info.name}" for info in pkgutil.iter_modules([str(package)])
                  if not info.name.startswith("_"))
    for module in found:
        importlib.import_module(module)
    return found


def names() -> list[str]:
    """Every method name: the built-ins and any registered at run time."""
    import_builtins()
    return sorted(REGISTRY)


def is_registered(name: str) -> bool:
    """Whether a class is registered under `name` (the built-ins imported first)."""
    import_builtins()
    return name in REGISTRY


def _unknown(name: str) -> KeyError:
    return KeyError(f"unknown method {name!r}; registered: {names()}")


def get(name: str) -> type:
    """The registered class of method `name`."""
    import_builtins()
    try:
        return REGISTRY[name]
    except KeyError:
        raise _unknown(name) from None


def support(name: str) -> Support:
    """The cells method `name` supports (its class's `support`)."""
    return get(name).support


def family(name: str) -> str:
    """Method `name`'s family (its class's `family`): "flexible", "rigid", "sysid" or "other"."""
    return get(name).family


def constructor_hyperparameters(cls: type) -> frozenset[str] | None:
    """The keyword arguments cls's constructor accepts, seed aside; None when it
    takes any (**kwargs, as Method's own constructor does)."""
    parameters = list(inspect.signature(cls.__init__).parameters.values())[1:]  # drop self
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters):
        return None
    kinds = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    return frozenset(p.name for p in parameters if p.kind in kinds and p.name != "seed")


def own_hyperparameters(name: str) -> frozenset[str]:
    """The hyper-parameters method `name` has beside those it takes from its
    class's hyperparameters_of (nn-ensemble: n_members, stacked); all of them
    for a method that takes none."""
    other = get(name).hyperparameters_of
    return (hyperparameters(name) or frozenset()) - (hyperparameters(other) or frozenset() if other else frozenset())


def inherit(entries: dict) -> dict:
    """The config's `methods` entries with the hyper-parameters each takes
    from another method's entry filled in (its class's hyperparameters_of,
    where the config has that entry): the other's, then its own over them.
    A new mapping; the entries given are not changed, and an entry inherited
    already comes out the same (the workflow, the command and the results
    page all call it)."""
    out = {}
    for name, entry in entries.items():
        other = get(name).hyperparameters_of if is_registered(name) else None
        if other in entries:
            given = entry.get("hyperparameters") or {}
            entry = dict(entry, hyperparameters={**(entries[other].get("hyperparameters") or {}), **given})
        out[name] = entry
    return out


def hyperparameters(name: str) -> frozenset[str] | None:
    """The hyper-parameter names method `name` accepts: its constructor's
    parameters; None when it accepts any."""
    return constructor_hyperparameters(get(name))
