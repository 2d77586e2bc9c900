"""The benchmark grid's names, defined once. A cell is one (horizon p,
history h, averaging) of the grid (`Cell`, short form ``p{p}_h{h}_{avg|raw}``,
p and h as in the paper's eq. (1)); a model key is a trained model's place:
(variant, dataset, training block, method, cell) (`ModelKey`, path
``{variant}/{dataset}/b{block}/{method}/p{p}_h{h}_{avg|raw}``; block: the
controller distribution whose training rollouts the model saw, b0 the
paper's); a label names a method at a history and averaging as the paper's
figures do ("avg-nn-his10")."""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass
from typing import NamedTuple

#: the data variants: the robot's recordings and their simulated twin
VARIANTS = ("real", "sim")
#: the datasets: the two controller families of the release
DATASETS = ("Sines", "GPs")
AVERAGING_TAGS = {True: "avg", False: "raw"}
#: a cell's short form, with Snakemake's wildcard names: p = horizon, h = history, avg = averaging tag
CELL = "p{p}_h{h}_{avg}"
#: a model's key (its path below models/ and errors/, its MLflow tag), with the same wildcard names
KEY = "{variant}/{dataset}/b{block}/{method}/" + CELL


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


class Cell(NamedTuple):
    """One (horizon p, history h, averaging) of the grid: a model's input
    layout, the last part of its key ("p10_h1_avg")."""

    p: int
    h: int
    averaging: bool

    @classmethod
    def parse(cls, values) -> "Cell":
        """From [p, h, "avg" | "raw"] as the rules and paths write it."""
        p, h, tag = values
        return cls(int(p), int(h), is_averaging(tag))

    @classmethod
    def from_name(cls, name: str) -> "Cell":
        """The inverse of `name`: "p10_h1_raw"."""
        match = re.fullmatch(r"p(\d+)_h(\d+)_(\w+)", str(name))
        if not match:
            raise ValueError(f"cell {name!r}: expected {CELL}")
        return cls.parse(match.groups())

    @property
    def name(self) -> str:
        return cell_name(self.p, self.h, self.averaging)

    @property
    def wildcards(self) -> dict:
        """{p, h, avg} as Snakemake's wildcards spell them."""
        return {"p": self.p, "h": self.h, "avg": averaging_tag(self.averaging)}


def cells(benchmark: dict) -> list[Cell]:
    """Every cell of the benchmark grid (the config's benchmark section), in
    the order horizons, histories, averaging."""
    return [Cell(int(p), int(h), bool(a)) for p in benchmark["horizons"] for h in benchmark["histories"]
            for a in benchmark["averaging"]]


#: the wildcards whose values are integers
INTEGER_WILDCARDS = ("block", "p", "h")


def typed_wildcards(wildcards: dict) -> dict:
    """A job's wildcards with block, p and h as ints (avg stays "avg" | "raw")."""
    return {name: int(value) if name in INTEGER_WILDCARDS else value for name, value in wildcards.items()}


def block_tag(block: int) -> str:
    """"b{block}": a training block's name in paths, keys and the report (b0: the paper's)."""
    return f"b{int(block)}"


#: a model run's name in MLflow's runs table: the cell first, short enough not
#: to be cut; the experiment names the dataset, the tag transdyn.key the key
RUN_NAME = "{method} p{p} h{h} {avg} · {variant} b{block}"
#: its MLflow logged model's name (MLflow refuses "/", ":", "." and "%" in one)
MODEL_NAME = "{method}-p{p}-h{h}-{avg}-{variant}-b{block}"
#: the method-name prefix of a one-step model's recursive rollouts: "rec-linear"
RECURSIVE_PREFIX = "rec-"


def trained_method(method: str) -> str:
    """The method whose trained model a key's rows come from: "rec-linear" -> "linear", "nn" -> "nn"."""
    return method.removeprefix(RECURSIVE_PREFIX)


#: what a method name may hold (core.paths.WILDCARDS reads it too)
METHOD_PATTERN = r"[A-Za-z0-9_-]+"
_KEY_PATTERN = re.compile(rf"({'|'.join(VARIANTS)})/({'|'.join(DATASETS)})/b(\d+)/({METHOD_PATTERN})/(p\d+_h\d+_\w+)")


@dataclass(frozen=True, order=True)
class ModelKey:
    """One trained model's place in the grid (or one recursive rollout's:
    method "rec-<method>"): its path below models/ and errors/, its MLflow
    tag, run name and logged model's name, and its jobs' wildcards, all
    spelled from these five fields."""

    variant: str
    dataset: str
    block: int
    method: str
    cell: Cell

    def __post_init__(self):
        if not isinstance(self.cell, Cell):
            raise TypeError(f"ModelKey.cell: a grid.Cell expected, got {self.cell!r}")
        object.__setattr__(self, "block", int(self.block))

    @classmethod
    def from_wildcards(cls, wildcards) -> "ModelKey":
        """From a job's wildcards (or any mapping with variant, dataset, block,
        method, p, h and avg, as strings or typed)."""
        return cls(str(wildcards["variant"]), str(wildcards["dataset"]), int(wildcards["block"]),
                   str(wildcards["method"]), Cell.parse([wildcards["p"], wildcards["h"], wildcards["avg"]]))

    @classmethod
    def parse(cls, text: str) -> "ModelKey":
        """The inverse of `path`: "real/Sines/b0/nn/p10_h1_raw"; as strict as
        core.paths.parse of a path ending in it (a known variant and dataset,
        a method name of letters, digits, "_" and "-")."""
        match = _KEY_PATTERN.fullmatch(str(text))
        if not match:
            raise ValueError(f"model key {text!r}: expected {KEY} (variant {' or '.join(VARIANTS)}, "
                             f"dataset {' or '.join(DATASETS)})")
        variant, dataset, block, method, cell = match.groups()
        return cls(variant, dataset, int(block), method, Cell.from_name(cell))

    @property
    def wildcards(self) -> dict:
        """{variant, dataset, block, method, p, h, avg} as the rules name them
        (block, p and h ints), in the order of the key's path."""
        return {"variant": self.variant, "dataset": self.dataset, "block": self.block, "method": self.method,
                **self.cell.wildcards}

    @property
    def path(self) -> str:
        """"real/Sines/b0/nn/p10_h1_raw": below models/ and errors/, and the run's MLflow tag."""
        return KEY.format(**self.wildcards)

    def __str__(self) -> str:
        return self.path

    @property
    def run_name(self) -> str:
        """"nn p1 h1 avg · real b3": the model run's name in the MLflow UI."""
        return RUN_NAME.format(**self.wildcards)

    @property
    def model_name(self) -> str:
        """"nn-p1-h1-avg-real-b3": the run's logged model's name (its
        ``runs:/<run id>/<name>`` URI) in the experiment's Models tab."""
        return MODEL_NAME.format(**self.wildcards)

    def replace(self, **changes) -> "ModelKey":
        """This key with some fields changed: key.replace(method="rec-nn", cell=Cell(10, 1, False))."""
        return dataclasses.replace(self, **changes)


def role_blocks(block: int, n_blocks: int) -> dict[str, int]:
    """{test role: the block whose test rollouts play it} for a model trained
    on `block`: "test_iid" is its own block's, "test_transfer_k" block k's
    (k != block). For block 0 these are the paper's names: test_transfer_1..3."""
    roles = {"test_iid": int(block)}
    roles.update({f"test_transfer_{k}": k for k in range(int(n_blocks)) if k != int(block)})
    return roles


def results_name(config: dict) -> str:
    """The results tree of this config's data: results/<name>/ (data.name,
    else data.source), so that results of different data never mix."""
    return config["data"].get("name") or config["data"]["source"]


def experiment_name(results_name: str, dataset: str) -> str:
    """One MLflow experiment per (data, dataset): runs on different data never share one."""
    return f"transdyn-{results_name}-{dataset}"


def method_label(method: str, history: int, averaging: bool, single_history: bool = False) -> str:
    """The paper's name of a method at a history and averaging, e.g. "avg-nn-his10", "linear-his1".

    A method that takes a single history (single_history; the system
    identification methods take h = 1 only) carries no history suffix, as
    the paper's Figure 4 names them plainly; evaluation.label_sets.label
    reads that from the method's class. A one-step model's recursive
    rollouts ("rec-<method>") are its label behind "rec-":
    "rec-avg-nn-his10", "rec-sysid-ls".
    """
    if method.startswith(RECURSIVE_PREFIX):
        return RECURSIVE_PREFIX + method_label(method[len(RECURSIVE_PREFIX):], history, averaging, single_history)
    label = f"avg-{method}" if averaging else method
    return label if single_history else f"{label}-his{int(history)}"
