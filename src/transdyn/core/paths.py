"""Every path template of a results tree (results/<name>/), declared once.
The rules build their paths from them (the braces are Snakemake's
wildcards) and `parse` reads the fields back out of a path (the data
manifest classifies files with it), so building and parsing cannot drift
apart. Figures and tables are declared in reporting/outputs.py."""

from __future__ import annotations

import re
from pathlib import Path

from transdyn.core.grid import AVERAGING_TAGS, CELL, DATASETS, KEY, METHOD_PATTERN, VARIANTS, ModelKey

RECORDING = "data/{variant}/{dataset}_full.npz"
SPLITS_DIR = "data/{variant}/splits"
SPLIT = SPLITS_DIR + "/{dataset}_{split}.npz"
NORMALIZATION = "data/{variant}/normalization/{dataset}_b{block}_" + CELL + ".npz"
MODEL = "models/" + KEY
#: + ".npz" (the errors file) or ".record.json" (its MLflow run's record)
ERRORS = "errors/" + KEY
SHIFT = "shift/{variant}_{dataset}_b{block}.csv"
MANIFEST = "manifest.json"
RUNS = "mlflow/runs.json"
#: written by the store check when the store lacks runs that runs.json names
STORE_CHECK = "mlflow/store_check.txt"

#: what each wildcard may hold, as a regular expression (the rules' wildcard_constraints too)
WILDCARDS = {
    "variant": "|".join(VARIANTS),
    "dataset": "|".join(DATASETS),
    "split": r"(?:training|validation)(?:_b\d+)?|test_iid|test_transfer_\d+",
    "block": r"\d+",
    "p": r"\d+",
    "h": r"\d+",
    "avg": "|".join(AVERAGING_TAGS.values()),
    "method": METHOD_PATTERN,
}


def under(root, template: str) -> str:
    """template below the results tree root, its wildcards left in braces."""
    return f"{root}/{template}"


def fill(template: str, **fields) -> str:
    """template with the given wildcards filled in, the others left in braces
    (in one pass: a value may itself hold braces, e.g. method="rec-{method}")."""
    return re.sub(r"\{(\w+)\}", lambda m: str(fields[m.group(1)]) if m.group(1) in fields else m.group(0),
                  template)


def _regex(template: str) -> re.Pattern:
    """A template as a regular expression matching the end of a path."""
    parts = re.split(r"\{(\w+)\}", template)
    body = "".join(re.escape(part) if k % 2 == 0 else f"(?P<{part}>{WILDCARDS[part]})"
                   for k, part in enumerate(parts))
    return re.compile(rf"(?:^|/){body}$")


def parse(template: str, path) -> dict | None:
    """{wildcard: value} of a path that template describes (at its end), else None."""
    match = _regex(template).search(Path(path).as_posix())
    return match.groupdict() if match else None


def split_file(out_dir, dataset: str, split: str) -> Path:
    """The file of one split in out_dir: SPLIT's file name, ``{dataset}_{split}.npz``."""
    return Path(out_dir) / fill(SPLIT.rsplit("/", 1)[1], dataset=dataset, split=split)


def model_dir_key(model_dir) -> ModelKey:
    """The key of a model directory (MODEL below any results tree)."""
    fields = parse(MODEL, model_dir)
    if fields is None:
        raise ValueError(f"{model_dir}: not a model directory (expected .../{MODEL})")
    return ModelKey.from_wildcards(fields)


def declared_as_written(declared, written, output: str) -> None:
    """Refuse before writing anything where a rule's declared outputs are not
    the files this stage writes (one name of each file: the rule's)."""
    declared, written = sorted(map(Path, declared)), sorted(map(Path, written))
    if declared != written:
        raise ValueError(f"output {output}: the rule declares {[str(p) for p in declared]}, "
                         f"but the stage writes {[str(p) for p in written]}")
