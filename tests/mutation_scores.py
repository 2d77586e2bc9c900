"""Share of mutants killed per module, from a finished `mutmut run` (make mutation).

mutmut 3 keeps, beside each mutated file (mutants/src/.../x.py.meta), the exit
code of the test run of every mutant, which mutmut's own table turns into a
status. Killed: the tests failed (or timed out, crashed, or a type check
caught it). Survived: the tests passed, or no test reaches the mutated
code (a change nothing would notice is a survivor too). Others (not yet
run, skipped, suspicious) are counted apart and left out of the share.

    .venv/bin/python tests/mutation_scores.py [mutants]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

#: the share of mutants each module's tests must kill
TARGET = 0.80


KILLED = {"killed", "timeout", "segfault", "caught by type check"}
SURVIVED = {"survived", "no tests"}


def scores(root: Path) -> dict[str, tuple[int, int, int]]:
    """{module: (killed, survived, other)} for every mutated module under root."""
    from mutmut.stats import status_by_exit_code

    out = {}
    for meta in sorted(root.rglob("*.py.meta")):
        statuses = [status_by_exit_code[code] for code in
                    json.loads(meta.read_text()).get("exit_code_by_key", {}).values()]
        killed = sum(status in KILLED for status in statuses)
        survived = sum(status in SURVIVED for status in statuses)
        out[str(meta.relative_to(root))[: -len(".meta")]] = (killed, survived, len(statuses) - killed - survived)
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
              + (f", {pending} not run or inconclusive" if pending else ""))
    print(f"target: {TARGET:.0%} killed in each module" + (" - not met" if short else " - met"))
    return 1 if short else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
