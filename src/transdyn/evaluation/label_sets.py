"""Which labels a claim of the paper is judged on, and which family each
method belongs to.

The paper's claims are decided on the paper's own methods (`PAPER_METHODS`);
everything else this benchmark adds (the closed-form `linear`, `nn-ensemble`,
recursive rollouts, a user's method) is ranked beside them in the "all"
label set, a sensitivity check of the same claims. A method's family is
its class's (`Method.family`, methods.family); the families follow the
paper's reading of its Figure 5: neural networks and Gaussian processes are
flexible learners that lose rank on transfer, the linear model and EQL are
rigid ones that gain.
"""

from __future__ import annotations

from transdyn import methods
from transdyn.core.grid import method_label, trained_method

#: the methods of the paper (its linear model was trained by SGD: linear-sgd)
PAPER_METHODS = ("nn", "svgp", "eql", "linear-sgd", "sysid-cad", "sysid-ls", "sysid-lmi")
#: the label sets a claim is computed on: the paper's decides, "all" is the sensitivity row
LABEL_SETS = ("paper", "all")
#: the paper's "linear-his10", per label set
LINEAR_HIS10 = {"paper": ("linear-sgd-his10",), "all": ("linear-his10", "linear-sgd-his10")}
#: the paper's "neural networks", per label set
NN_METHODS = {"paper": ("nn",), "all": ("nn", "nn-ensemble")}


def in_label_set(method: str, label_set: str) -> bool:
    """Does a method's label belong to the label set ("paper" or "all")?"""
    if label_set not in LABEL_SETS:
        raise ValueError(f"label set {label_set!r}: expected one of {', '.join(LABEL_SETS)}")
    return label_set == "all" or method in PAPER_METHODS


def is_sysid(method: str) -> bool:
    return family(method) == "sysid"


def family(method: str) -> str:
    """A registered method's family ("flexible", "rigid", "sysid", "other");
    "other" for a name no class is registered under (a recursive rollout's
    rec-<method>, a method of another checkout)."""
    return methods.family(method) if methods.is_registered(method) else "other"


def label(method: str, history: int, averaging: bool) -> str:
    """The paper's name of a method (or its recursive rollouts) at a history
    and averaging (core.grid.method_label): without a history suffix where
    the method's class supports a single history, as the sysid methods do."""
    trained = trained_method(method)
    histories = methods.support(trained).histories if methods.is_registered(trained) else None
    return method_label(method, history, averaging, single_history=histories is not None and len(histories) == 1)


def paper_rows(frame):
    """The rows (of a long error or model table) of the paper's methods."""
    return frame[frame["method"].isin(PAPER_METHODS)]
