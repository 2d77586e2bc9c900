"""Share of mutants killed per module, from a finished `mutmut run` and the
hand-written mutants of tests/mutation_hand.py (make mutation).

mutmut 3 keeps, beside each mutated file (mutants/src/.../x.py.meta), the exit
code of the test run of every mutant, which mutmut's own table turns into a
status. Killed: the tests failed (or timed out, crashed, or a type check
caught it). Survived: the tests passed, or no test reaches the mutated
code (a change nothing would notice is a survivor too). Others (not yet
run, skipped, suspicious) are counted apart and left out of the share.
A survivor listed in EQUIVALENT changes nothing a caller can see; it still
counts as a survivor, and the page says why it is left.

    .venv/bin/python tests/mutation_scores.py [mutants] [--write docs/mutation.md] [--modules src/a.py ...]
"""

from __future__ import annotations

import datetime
import json
import os
import re
import subprocess
import sys
from collections import Counter
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

#: the share of mutants each module's tests must kill
TARGET = 0.80

KILLED = {"killed", "timeout", "segfault", "caught by type check"}
SURVIVED = {"survived", "no tests"}

#: surviving mutants that change nothing observable: mutant name -> why
#: why a mutant that only changes how a rollout is batched is equivalent
_BATCHES = ("only the batches change: the same rows predicted by the same model, some of them more than once "
            "(tests/test_recursive.py: batches change nothing)")

#: why a mutant of code that runs at import time survives (not equivalent: mutmut cannot reach it)
_IMPORT_TIME = ("not reachable by mutmut: import-time code (NeuralNetworkEnsemble's signature) runs unmutated "
                "before a mutant is chosen; test_registry checks the signature it builds")

EQUIVALENT: dict[str, str] = {
    # numpy < 2 (the lock's) reads any negative size as the one unknown dimension
    "transdyn.evaluation.recursive.x__inputs__mutmut_21": "numpy < 2 reads reshape(n, -2) as reshape(n, -1)",
    "transdyn.evaluation.recursive.x__inputs__mutmut_27": "numpy < 2 reads reshape(n, -2) as reshape(n, -1)",
    # the batch size only splits the work of a rollout
    "transdyn.evaluation.recursive.x_rollout__mutmut_1": "a default batch of 65537 rows instead of 65536: " + _BATCHES,
    "transdyn.evaluation.recursive.x_evaluate_rollouts__mutmut_1": "a default batch of 65537 rows instead of 65536: " + _BATCHES,
    "transdyn.evaluation.recursive.x_evaluate_rollouts__mutmut_46": "rollout's default batch size instead of the caller's: " + _BATCHES,
    "transdyn.evaluation.recursive.x_rollout__mutmut_87": "batches starting at every row: " + _BATCHES,
    "transdyn.evaluation.recursive.x_rollout__mutmut_90": "each batch from row 0: " + _BATCHES,
    "transdyn.evaluation.recursive.x_rollout__mutmut_91": "each batch to the last row: " + _BATCHES,
    "transdyn.evaluation.recursive.x_rollout__mutmut_92": "each batch from row 0: " + _BATCHES,
    # rankings: numpy and pandas defaults that are the values written out
    "transdyn.evaluation.rankings.x_paired_difference__mutmut_4": "the other operand's float makes the difference float",
    "transdyn.evaluation.rankings.x_paired_difference__mutmut_6": "the other operand's float makes the difference float",
    "transdyn.evaluation.rankings.x_paired_difference__mutmut_8": "the other operand's float makes the difference float",
    "transdyn.evaluation.rankings.x_paired_difference__mutmut_10": "the other operand's float makes the difference float",
    "transdyn.evaluation.rankings.x_paired_difference__mutmut_16": "rng.integers(n) draws from [0, n) as rng.integers(0, n) does, the same stream",
    "transdyn.evaluation.rankings.x_average_rank_matrix__mutmut_17": "rankdata's default method is \"average\"",
    "transdyn.evaluation.rankings.x_average_ranks__mutmut_32": "a 1-d mean is ranked as the one column the 2-d mean is",
    "transdyn.evaluation.rankings.x_average_ranks__mutmut_34": "a 1-d mean is ranked as the one column the 2-d mean is",
    "transdyn.evaluation.rankings.x_kind_matrix__mutmut_16": "pivot_table's default mean of the one value a cell has is that value",
    "transdyn.evaluation.rankings.x_kind_matrix__mutmut_43": "the error column is float64 already",
    "transdyn.evaluation.rankings.x_rank_correlation__mutmut_57": "tau pairs the two kinds' ranks label by label: the same in any common order",
    # nn: code run once, when the module is imported, before mutmut chooses a mutant
    **{f"transdyn.methods.nn.x__ensemble_signature__mutmut_{i}": _IMPORT_TIME for i in range(1, 8)},
}


def mutmut_statuses(root: Path) -> dict[str, dict[str, str]]:
    """{module path: {mutant name: status}} of every module mutmut mutated under root."""
    from mutmut.stats import status_by_exit_code

    out = {}
    for meta in sorted(root.rglob("*.py.meta")):
        codes = json.loads(meta.read_text()).get("exit_code_by_key", {})
        out[str(meta.relative_to(root))[: -len(".meta")]] = {name: status_by_exit_code[code]
                                                             for name, code in codes.items()}
    return out


def hand_statuses(path: Path) -> dict[str, dict[str, str]]:
    """{module path: {hand mutant id: "killed" | "survived"}} from mutation_hand.py's results."""
    out: dict[str, dict[str, str]] = {}
    if path.exists():
        for name, result in json.loads(path.read_text()).items():
            out.setdefault(result["module"], {})[f"hand:{name}"] = "killed" if result["killed"] else "survived"
    return out


def scores(statuses: dict[str, dict[str, str]]) -> dict[str, tuple[int, int, int]]:
    """{module: (killed, survived, other)} of merged(root)'s statuses."""
    out = {}
    for module, by_name in statuses.items():
        values = list(by_name.values())
        killed = sum(s in KILLED for s in values)
        survived = sum(s in SURVIVED for s in values)
        out[module] = (killed, survived, len(values) - killed - survived)
    return out


def merged(root: Path) -> dict[str, dict[str, str]]:
    """{module: {mutant name: status}} of mutmut's and the hand-written mutants under root."""
    statuses = mutmut_statuses(root)
    for module, by_name in hand_statuses(root / "hand.json").items():
        statuses.setdefault(module, {}).update(by_name)
    return dict(sorted(statuses.items()))


def _line(module: str, killed: int, survived: int, pending: int) -> str:
    tested = killed + survived
    share = killed / tested if tested else float("nan")
    return (f"{module}: {killed} of {tested} mutants killed ({share:.1%}), {survived} survived"
            + (f", {pending} not run or inconclusive" if pending else ""))


def _commit(root: Path) -> str:
    """The commit of the tree mutmut ran in (the one holding root, mutants/)."""
    proc = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root.resolve().parent, capture_output=True,
                          text=True)
    return proc.stdout.strip() or "unknown"


def _diff(name: str, root: Path) -> str:
    """mutmut's diff of one mutant (its changed lines only), read where root (mutants/) lies."""
    from mutmut.mutation.diff_apply import get_diff_for_mutant

    here = os.getcwd()
    os.chdir(root.resolve().parent)
    try:
        diff = get_diff_for_mutant(name)
    finally:
        os.chdir(here)
    return "\n".join(line for line in diff.splitlines()
                     if line.startswith(("-", "+")) and not line.startswith(("---", "+++")))


#: a row of the page's table: the module, then its cells (killed .. share, and
#: since per-row records: commit, date, state)
_ROW = re.compile(r"^\| `(?P<module>[^`]+)` \| (?P<cells>.*) \|$")
#: the commit and date of a page written before rows had their own
_OLD_STAMP = re.compile(r"on (?P<date>\d{4}-\d{2}-\d{2}) at commit (?P<commit>[0-9a-f]+)")
SURVIVORS = "## Surviving mutants"


def previous_rows(text: str) -> dict[str, dict]:
    """{module: {"counts": [killed, survived, not run, share], "commit", "date",
    "survivors": its section's lines}} of an earlier docs/mutation.md."""
    stamp = _OLD_STAMP.search(text)
    rows = {}
    for line in text.split(SURVIVORS)[0].splitlines():
        match = _ROW.match(line)
        if match:
            cells = [c.strip() for c in match["cells"].split("|")]
            commit, date = (cells[4], cells[5]) if len(cells) > 5 else (stamp["commit"], stamp["date"]) if stamp \
                else ("unknown", "unknown")
            rows[match["module"]] = {"counts": cells[:4], "commit": commit, "date": date, "survivors": []}
    body = text.split(SURVIVORS, 1)[1] if SURVIVORS in text else ""
    for section in re.split(r"^(?=### `)", body, flags=re.M)[1:]:
        module = re.match(r"### `([^`]+)`", section)[1]
        if module in rows:
            rows[module]["survivors"] = section.rstrip().splitlines() + [""]
    return rows


def state(module: str, commit: str, repo: Path = REPO) -> str:
    """"current", or "stale" where the module changed between the row's commit and HEAD."""
    if commit == "unknown":
        return "unknown"
    proc = subprocess.run(["git", "diff", "--quiet", commit, "HEAD", "--", module], cwd=repo, capture_output=True)
    return {0: "current", 1: "stale: changed since"}.get(proc.returncode, "unknown")


def _counts(killed: int, survived: int, pending: int) -> list[str]:
    tested = killed + survived
    return [str(killed), str(survived), str(pending), f"{killed / tested:.1%}" if tested else "-"]


def _survivor_lines(module: str, by_name: dict, hand: dict, root: Path) -> list[str]:
    """The section of one module: its survivors with their change, the functions no test runs."""
    survivors = [name for name, status in by_name.items() if status == "survived"]
    untested = Counter(name.rsplit("__mutmut_", 1)[0] for name, status in by_name.items() if status == "no tests")
    if not survivors and not untested:
        return []
    lines = [f"### `{module}`", ""]
    if untested:
        lines += ["No test runs: " + ", ".join(f"`{name}` ({n})" for name, n in sorted(untested.items())), ""]
    for name in survivors:
        change = (hand[name[len("hand:"):]]["change"] if name.startswith("hand:") else _diff(name, root))
        why = EQUIVALENT.get(name, "not known to be equivalent: a test to write")
        lines += [f"- `{name}`: {why}", "", "  ```", *[f"  {c}" for c in change.splitlines()], "  ```", ""]
    return lines


def page(root: Path, previous: str = "", modules=None) -> str:
    """docs/mutation.md: the score per module, each row with the commit and
    date of its run and whether the module changed since, and every survivor.
    The modules of this run (all under root, or only `modules`) replace their
    rows; the other rows of the previous page stay as they were."""
    statuses = {m: s for m, s in merged(root).items() if not modules or m in modules}
    found = scores(statuses)
    hand = json.loads((root / "hand.json").read_text()) if (root / "hand.json").exists() else {}
    rows = previous_rows(previous)
    today, commit = datetime.date.today().isoformat(), _commit(root)
    for module, counts in found.items():
        rows[module] = {"counts": _counts(*counts), "commit": commit, "date": today,
                        "survivors": _survivor_lines(module, statuses[module], hand, root)}
    lines = ["# Mutation scores", "",
             "Generated by `make mutation` (tests/mutation_scores.py --write; `MODULES=...` reruns some modules "
             "and keeps the other rows): mutmut's mutants of the modules that decide the numbers "
             "(`[tool.mutmut]` in pyproject.toml) and the hand-written ones of tests/mutation_hand.py "
             "(module-level constants and `@property` members, which mutmut does not mutate). Each row is "
             "from its own run (commit, date); a row whose module changed since is stale. The floor is "
             f"{TARGET:.0%} killed in each module.", "",
             "| module | killed | survived | not run | share killed | commit | date | state |",
             "|---|---:|---:|---:|---:|---|---|---|"]
    for module, row in sorted(rows.items()):
        lines.append(f"| `{module}` | {' | '.join(row['counts'])} | {row['commit']} | {row['date']} | "
                     f"{state(module, row['commit'])} |")
    pending = sum(int(row["counts"][2]) for row in rows.values())
    if pending:
        lines += ["", f"**Not finished**: {pending} mutants not run yet (`make mutation` resumes where it "
                  "stopped); their modules' shares are of the mutants run so far."]
    lines += ["", SURVIVORS, "",
              "Each with its change; an equivalent one (nothing a caller can see changes) says why. "
              "Mutants that no selected test runs are listed by function.", ""]
    for module, row in sorted(rows.items()):
        lines += row["survivors"]
    return "\n".join(lines).rstrip() + "\n"


def main(argv: list[str]) -> int:
    write = None
    if "--write" in argv:
        at = argv.index("--write")
        write, argv = Path(argv[at + 1]), argv[:at] + argv[at + 2:]
    modules = None
    if "--modules" in argv:
        at = argv.index("--modules")
        modules, argv = set(argv[at + 1:]), argv[:at]
    root = Path(argv[0] if argv else "mutants")
    found = {m: c for m, c in scores(merged(root)).items() if not modules or m in modules}
    if not found:
        print(f"no mutmut results under {root}/ (run `make mutation` first)", file=sys.stderr)
        return 1
    short = False
    for module, counts in found.items():
        killed, survived, _ = counts
        short |= not (killed / (killed + survived) if killed + survived else float("nan")) >= TARGET
        print(_line(module, *counts))
    print(f"target: {TARGET:.0%} killed in each module" + (" - not met" if short else " - met"))
    if write:
        write.write_text(page(root, write.read_text() if write.exists() else "", modules))
        print(f"wrote {write}")
    return 1 if short else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
