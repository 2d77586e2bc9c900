"""The method registry: which methods exist, where each built-in lives, the
(p, h, averaging) settings it supports and the hyper-parameters its
constructor accepts.

Built-in methods are imported on first use (`get`), so a job that trains or
evaluates the linear model never pays for importing torch or TensorFlow. The
declarations sit here, next to each module's name, so the config validation
(run at every Snakemake start) reads them without importing torch,
TensorFlow or cvxpy; `register` hands the support declaration to the class,
and tests/test_registry.py checks the hyper-parameter names against each
constructor's signature. A leaf of the methods package: base.py imports it,
never the other way round.
"""

from __future__ import annotations

import importlib
import inspect
from dataclasses import dataclass
from typing import NamedTuple

#: name -> the registered class (a Method subclass), filled by `register`
REGISTRY: dict[str, type] = {}


@dataclass(frozen=True)
class Support:
    """The settings a method can be run at (None = any)."""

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
    support: Support   # the (p, h, averaging) settings the method can run at
    hyperparameters: frozenset[str]  # the constructor's keyword arguments, seed aside


#: system identification: history 1 only (the model takes one state), no
#: averaging (it needs every torque), no p = 1000 (forward integration too
#: costly, as in the paper)
SYSID = Support(horizons=(1, 10, 100), histories=(1,), averaging=(False,))

#: hyper-parameters of each constructor (the config's methods.<name>.hyperparameters)
LINEAR = frozenset({"ridge", "jitter", "batch_size", "max_windows", "gram_budget_gflop"})
#: the plateau rule of every iterative learner (methods/plateau.py)
PLATEAU = frozenset({"patience", "lr_factor", "lr_cuts", "min_delta"})
LINEAR_SGD = PLATEAU | {"lr", "batch_size", "max_epochs", "max_batches_per_epoch", "validation_windows",
                        "weight_average"}
NN = PLATEAU | {"grid", "batch_size", "max_epochs", "max_batches_per_epoch", "max_validation_windows", "device",
                "cache_mb", "weight_average"}
SVGP = PLATEAU | {"n_inducing", "batch_size", "n_steps", "learning_rate", "eval_every", "n_eval", "lengthscale",
                  "noise_variance", "predict_batch", "natgrad_gamma", "init", "device"}
EQL = PLATEAU | {"grid", "epochs_phase1", "epochs_phase2", "division_threshold", "batch_size", "adam_beta1",
                 "log_alpha_init", "max_batches_per_epoch", "max_validation_windows", "device", "cache_mb",
                 "weight_average"}
SYSID_CAD = frozenset({"dt", "viscous_friction"})
SYSID_FIT = frozenset({"dt", "smoothing_sigma", "cut_fraction", "n_samples", "regularization"})
SYSID_LS = SYSID_FIT | {"armature"}
SYSID_LMI = SYSID_FIT | {"solver", "mass_bounds"}

#: registry name -> where it lives, what it supports, which hyper-parameters it takes
BUILTIN = {
    "linear": Builtin("transdyn.methods.linear", Support(), LINEAR),
    "linear-sgd": Builtin("transdyn.methods.linear", Support(), LINEAR_SGD),
    "nn": Builtin("transdyn.methods.nn", Support(), NN),
    "nn-ensemble": Builtin("transdyn.methods.nn", Support(), NN | {"n_members"}),
    "svgp": Builtin("transdyn.methods.svgp", Support(), SVGP),
    "eql": Builtin("transdyn.methods.eql", Support(averaging=(True,)), EQL),   # the paper's EQL averages
    "sysid-cad": Builtin("transdyn.methods.sysid", SYSID, SYSID_CAD),
    "sysid-ls": Builtin("transdyn.methods.sysid", SYSID, SYSID_LS),
    "sysid-lmi": Builtin("transdyn.methods.sysid", SYSID, SYSID_LMI),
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
    """The settings method `name` supports, without importing a built-in's module."""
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


def hyperparameters(name: str) -> frozenset[str] | None:
    """The hyper-parameter names method `name` accepts, without importing a
    built-in's module: a built-in's declaration, else (a method registered at
    run time) its constructor's signature; None when it accepts any."""
    if name in BUILTIN:
        return BUILTIN[name].hyperparameters
    if name in REGISTRY:
        return constructor_hyperparameters(REGISTRY[name])
    raise _unknown(name)
