"""The version of each file format transdyn writes. Every writer stamps its
file with the version; every reader refuses a file of another (or no)
version with one line that names the file and the rule that rewrites it.
Bump a version when a format changes; never read the old one."""

from __future__ import annotations

#: kind -> (version, what rewrites a file of that kind)
FORMATS = {
    "errors": (1, "rerun the evaluate and rollout jobs: snakemake -j2 -R evaluate rollout"),
    "model": (2, "retrain it: snakemake -j2 -R train_<method>"),
    "normalization": (1, "rerun the normalize jobs: snakemake -j2 -R normalize"),
    "reference": (1, "export it again: transdyn reference export results/<name>"),
}


class FormatError(ValueError):
    """A file of a format version this transdyn does not read."""


def version(kind: str) -> int:
    """The version of `kind` files that this transdyn writes and reads."""
    return FORMATS[kind][0]


def require_version(path, kind: str, found) -> None:
    """Refuse a `kind` file whose stored version `found` (None: none stored) is not ours."""
    expected, remedy = FORMATS[kind]
    if found is None or int(found) != expected:
        stored = "no format version" if found is None else f"format version {int(found)}"
        raise FormatError(f"{path}: a {kind} file of {stored}; this transdyn reads version {expected} only "
                          f"({remedy})")
