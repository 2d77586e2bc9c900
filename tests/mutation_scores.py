"""Share of mutants killed per module, from a finished `mutmut run` (make mutation).

mutmut 3 keeps, beside each mutated file (mutants/src/.../x.py.meta), the exit
code of the test run of every mutant: non-zero means the tests caught it
(killed), 0 that it survived; None or absent, not yet run.

    .venv/bin/python tests/mutation_scores.py [mutants]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

#: the share of mutants each module's tests must kill
TARGET = 0.80


def scores(root: Path) -> dict[str, tuple[int, int, int]]:
    """{module: (killed, survived, not run)} for every mutated module under root."""
    out = {}
    for meta in sorted(root.rglob("*.py.meta")):
        codes = json.loads(meta.read_text()).get("exit_code_by_key", {}).values()
        killed = sum(code not in (None, 0) for code in codes)
        survived = sum(code == 0 for code in codes)
        out[str(meta.relative_to(root))[: -len(".meta")]] = (killed, survived, sum(c is None for c in codes))
    return out


def main(argv: list[str]) -> int:
    root = Path(argv[0] if argv else "mutants")
    found = scores(root)
    if not found:
        print(f"no mutmut results under {root}/ (run `make mutation` first)", file=sys.stderr)
        return 1
    short = False
    for module, (killed, survived, pending) in found.items():
        tested = killed + survived
        share = killed / tested if tested else float("nan")
        short |= not share >= TARGET
        print(f"{module}: {killed} of {tested} mutants killed ({share:.1%}), {survived} survived"
              + (f", {pending} not run" if pending else ""))
    print(f"target: {TARGET:.0%} killed in each module" + (" - not met" if short else " - met"))
    return 1 if short else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
