"""The benchmark grid's names, defined once: a model's cell is (variant,
dataset, method, horizon, history, averaging); paths and MLflow keys write it
in the short form ``{variant}/{dataset}/{method}/p{horizon}_h{history}_{avg|raw}``
(p and h as in the paper's eq. (1)); labels name a method setting as the
paper's figures do ("avg-nn-his10")."""

from __future__ import annotations

AVERAGING_TAGS = {True: "avg", False: "raw"}
#: a cell's short form, with Snakemake's wildcard names: p = horizon, h = history, avg = averaging tag
CELL = "p{p}_h{h}_{avg}"


def averaging_tag(averaging: bool) -> str:
    """"avg" for averaged actions, "raw" for the p raw actions."""
    return AVERAGING_TAGS[bool(averaging)]


def is_averaging(tag: str) -> bool:
    """The inverse of averaging_tag; anything else is refused."""
    for averaging, known in AVERAGING_TAGS.items():
        if tag == known:
            return averaging
    raise ValueError(f"averaging tag {tag!r}: expected 'avg' or 'raw'")


def cell_name(horizon: int, history: int, averaging: bool) -> str:
    """"p{horizon}_h{history}_{avg|raw}", the last part of a model's key."""
    return CELL.format(p=int(horizon), h=int(history), avg=averaging_tag(averaging))


def model_key(variant: str, dataset: str, method: str, horizon: int, history: int, averaging: bool) -> str:
    """The stable key of one trained model: its place in the grid."""
    return f"{variant}/{dataset}/{method}/{cell_name(horizon, history, averaging)}"


def experiment_name(label: str, dataset: str) -> str:
    """One MLflow experiment per (data, dataset): runs on different data never share one."""
    return f"transdyn-{label}-{dataset}"


def method_label(method: str, history: int, averaging: bool) -> str:
    """The paper's name of a method setting, e.g. "avg-nn-his10", "linear-his1".

    System identification methods ("sysid-*") only take h = 1, so they carry
    no history suffix (the paper's Figure 4 names them plainly).
    """
    label = f"avg-{method}" if averaging else method
    if method.startswith("sysid-"):
        return label
    return f"{label}-his{int(history)}"
