"""docs/results.md, generated from one run's tables.

Every number on the page comes from the tables, records and report of one
results tree (`results/<name>/`), and the page says which: the data, the
budget, the commit the tables were built at and the commits the models were
trained at. Nothing is copied by hand, so the page is as true as the run.

    transdyn results-doc results/quick --out docs/results.md
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
from collections.abc import Callable
from pathlib import Path

import pandas as pd
import yaml

from transdyn.core.files import write_atomically
from transdyn.core.revision import git_reader, worktree_reader
from transdyn.data.fingerprint import emulator_code_digest, modules_of, recording_digest
from transdyn.core.paths import MANIFEST
from transdyn.evaluation.findings import FAILS, HOLDS, INCONCLUSIVE, UNTESTABLE
from transdyn.evaluation.findings import markdown as findings_markdown
from transdyn.methods import inherit
from transdyn.reporting.outputs import BY_KEY
from transdyn.reporting.report import report_commit

#: the run's files the page reads, relative to its results tree (declared in reporting/outputs.py)
RUN_FILES = {key: BY_KEY[key].path for key in ("findings", "ranks", "convergence", "rotation", "gap_intervals",
                                                 "report")} | {"manifest": MANIFEST}
RANK_SHOWN = ("label", "iid_rank", "iid_low", "iid_high", "p_best_iid", "transfer_rank", "transfer_low",
              "transfer_high", "p_best_transfer")


#: what the page's numbers rest on, besides the commit: a page whose digests
#: differ from the checkout's is stale (stale_digests)
DIGEST_NAMES = ("default config", "emulator code", "data")
CONFIG_FILE = "workflow/config/config.yaml"   # in git: the file DEFAULT_CONFIG links to
_STAMP = re.compile(r"<!-- digests: (\{.*?\}) -->")


def digests(read: Callable[[str], bytes] | None = None) -> dict[str, str | None]:
    """DIGEST_NAMES -> 12 hex digits: the default config file (its parsed
    content, so comments do not count), the emulator's code, and the data it
    records with that config (fingerprint.recording_digest; None off the emulator).
    read(path) -> bytes of a repository file; default: this checkout's."""
    read = read or worktree_reader
    config = yaml.safe_load(read(CONFIG_FILE))
    # its meaning, not its spelling: a method's inherited hyper-parameters count whether given or inherited
    config["methods"] = inherit(config["methods"])
    module = modules_of(read)
    canonical = json.dumps(config, sort_keys=True, separators=(",", ":")).encode()
    return dict(zip(DIGEST_NAMES, (hashlib.sha256(canonical).hexdigest()[:12], emulator_code_digest(module),
                                   recording_digest(config, module))))


def stale_digests(page) -> list[str]:
    """One line per digest a generated page records that differs from this
    checkout's ([] when the page is current); ValueError without a record."""
    page = Path(page)
    found = _STAMP.search(page.read_text(encoding="utf-8"))
    if not found:
        raise ValueError(f"{page}: records no digests (regenerate it with transdyn results-doc)")
    recorded, now = json.loads(found.group(1)), digests()
    return [f"{page}: {name} digest {recorded.get(name)} differs from this checkout's {now[name]}: rerun the "
            "default (make reproduce) and regenerate the page" for name in DIGEST_NAMES
            if recorded.get(name) != now[name]]


def _table(df: pd.DataFrame, columns=None) -> str:
    """A DataFrame as a Markdown table, floats to 3 significant digits."""
    df = df[list(columns)] if columns else df
    cells = [[f"{v:.3g}" if isinstance(v, float) else str(v) for v in row] for row in df.itertuples(index=False)]
    lines = ["| " + " | ".join(map(str, df.columns)) + " |", "|" + "---|" * len(df.columns)]
    return "\n".join(lines + ["| " + " | ".join(c.replace("|", "/") for c in row) + " |" for row in cells])


def _run_files(run: Path) -> dict[str, Path]:
    paths = {key: run / name for key, name in RUN_FILES.items()}
    missing = [str(p) for p in paths.values() if not p.is_file()]
    if missing:
        raise FileNotFoundError(f"{run}: not a finished run's results tree, missing {', '.join(missing)}")
    return paths


def _model_commits(run: Path) -> tuple[dict[str, int], set[str]]:
    """{commit: models evaluated there} and the budgets, from the run's records."""
    commits, budgets = {}, set()
    for path in sorted((run / "errors").rglob("*.record.json")):
        tags = json.loads(path.read_text()).get("tags", {})
        commit = str(tags.get("git_commit", "unknown"))
        commits[commit] = commits.get(commit, 0) + 1
        budgets.add(str(tags.get("budget", "unknown")))
    return commits, budgets


def _header(run: Path, paths: dict, convergence: pd.DataFrame) -> list[str]:
    manifest = json.loads(paths["manifest"].read_text())
    commits, budgets = _model_commits(run)
    trained = ", ".join(f"{c} ({n} models)" for c, n in sorted(commits.items()))
    # the digests where the models were trained (one known commit), else this checkout's
    at = next(iter(commits)) if len(commits) == 1 and "unknown" not in commits else None
    stamp = digests(git_reader(at) if at else worktree_reader)
    shown = int(convergence["converged"].sum())
    total = int(convergence["models"].sum())
    lines = ["# Results of one run", "",
             f"Generated by `transdyn results-doc {run}` from that run's tables; nothing here is copied "
             "by hand. Rerun it after a new run to replace the page.", "",
             f"- **Data:** `{manifest.get('data_source')}` (results name `{manifest.get('results_name')}`), "
             f"recorded {manifest.get('created')}",
             f"- **Budget:** {', '.join(sorted(budgets))}",
             f"- **Tables built at commit** {report_commit(paths['report'])}; **models evaluated at** {trained}",
             f"- **Convergence:** {shown} of {total} models shown converged (the rest decide nothing: "
             "their claims are inconclusive)",
             "- **Intervals** resample the test rollouts only: each label is one trained model (one training "
             "seed), so the spread between training runs is not in them (resampling seeds too would cost "
             "3 trainings of the deciding labels, beyond this run's budget)",
             f"- **Digests** (at {f'commit {at}' if at else 'the checkout that wrote this page'}): "
             + ", ".join(f"{name} `{value}`" for name, value in stamp.items())
             + ". A test fails when the checkout's differ: then rerun the default and regenerate the page.",
             f"<!-- digests: {json.dumps(stamp, sort_keys=True)} -->"]
    if manifest.get("data_source") == "emulator":
        lines += ["", "> These results come from the lab emulator, not the real robot."]
    if shown < total:
        lines += ["", f"> **Preview.** {total - shown} models are not shown converged; "
                      "the findings below are not the benchmark's answer."]
    return lines


def _best(part: pd.DataFrame, kind: str) -> tuple[str, float, float]:
    """The label with the best average rank on kind, its rank and P(best)."""
    row = part.sort_values([f"{kind}_rank", "label"]).iloc[0]
    return row["label"], float(row[f"{kind}_rank"]), float(row[f"p_best_{kind}"])


def _verdict_counts(rows: pd.DataFrame) -> str:
    """"4 hold, 2 do not hold and 5 are inconclusive (3 because ..., 2 because ...)"."""
    counts = rows["verdict"].value_counts()
    open_ = rows[rows["verdict"] == INCONCLUSIVE]
    by_convergence = int(open_["note"].fillna("").str.contains("not shown converged").sum())
    why = (f" ({by_convergence} because a model not shown converged decides them, "
           f"{len(open_) - by_convergence} because the evidence clears its threshold neither way)") if len(open_) else ""
    untestable = f"; {counts[UNTESTABLE]} are not testable on this run" if counts.get(UNTESTABLE) else ""
    holds, fails, open_n = (int(counts.get(v, 0)) for v in (HOLDS, FAILS, INCONCLUSIVE))
    return (f"{holds} {'holds' if holds == 1 else 'hold'}, {fails} {'does' if fails == 1 else 'do'} not hold "
            f"and {open_n} {'is' if open_n == 1 else 'are'} inconclusive{why}{untestable}")


#: what the real variant's recordings are, per data source (the emulator's stand in for the robot)
REAL_VARIANT = {"emulator": "the real variant: the lab emulator's recordings, not the robot's"}


def answer(found: pd.DataFrame, ranks: pd.DataFrame, source: str) -> list[str]:
    """The page's opening: per dataset, the best label on iid and on transfer
    with P(best), tau between the two orderings (claim d3's), and how the
    paper's claims came out; every number read from the run's tables.
    source: the run's data source (data.source), which says what "real" is."""
    real = REAL_VARIANT.get(source, "real robot data")
    lines = []
    for dataset, part in ranks[ranks["label_set"] == "paper"].groupby("dataset"):
        rows = found[(found["label_set"] == "paper") & (found["dataset"] == dataset)]
        (iid, iid_rank, iid_p), (tr, tr_rank, tr_p) = _best(part, "iid"), _best(part, "transfer")
        if iid == tr:
            best = (f"**{iid}** ranks best on both iid (average rank {iid_rank:.2f}, best in {iid_p:.0%} of the "
                    f"bootstrap resamples) and transfer data ({tr_rank:.2f}, {tr_p:.0%})")
        else:
            best = (f"**{iid}** ranks best on iid data (average rank {iid_rank:.2f}, best in {iid_p:.0%} of the "
                    f"bootstrap resamples) and **{tr}** on transfer data ({tr_rank:.2f}, {tr_p:.0%})")
        d3 = rows[rows["id"] == "d3"]
        tau = (f" Kendall's tau between the iid and transfer orderings is {d3['estimate'].iloc[0]:.2f} "
               f"[{d3['low'].iloc[0]:.2f}, {d3['high'].iloc[0]:.2f}]." if len(d3) and pd.notna(d3["low"].iloc[0])
               else "")
        lines.append(f"On {dataset} ({real}; the paper's methods), {best}.{tau} Of the paper's "
                     f"{len(rows)} claims, {_verdict_counts(rows)}.")
    return lines


def results_markdown(run) -> str:
    """The page for one results tree (results/<name>/)."""
    run = Path(run)
    paths = _run_files(run)
    found, ranks = pd.read_csv(paths["findings"]), pd.read_csv(paths["ranks"])
    convergence, rotation = pd.read_csv(paths["convergence"]), pd.read_csv(paths["rotation"])
    parts = _header(run, paths, convergence)
    source = json.loads(paths["manifest"].read_text()).get("data_source", "")
    parts[3:3] = ["## The answer", "", *answer(found, ranks, source), ""]
    parts += ["", "## Findings on the paper's methods", "", findings_markdown(found, "paper"),
              "", "## Findings on every label (sensitivity)", "", findings_markdown(found, "all")]
    for dataset, part in ranks[ranks["label_set"] == "paper"].groupby("dataset"):
        parts += ["", f"## Average ranks ({dataset}, the paper's methods; 95 % intervals, P(best))", "",
                  _table(part, RANK_SHOWN), "", f"![Figure 5, {dataset}](img/results-figure5-{dataset}.png)",
                  "", f"## Errors per horizon ({dataset})", "",
                  f"![Figure 4, {dataset}](img/results-figure4-{dataset}.png)"]
    gaps = pd.read_csv(paths["gap_intervals"])
    parts += ["", f"## {BY_KEY['gap_intervals'].title}", "", _table(gaps)]
    parts += ["", "## Convergence per method", "", _table(convergence),
              "", "## Rotation over training blocks", "",
              _table(rotation, ("dataset", "block", "best_iid", "best_transfer", "tau", "verdict", "not_converged"))]
    return "\n".join(parts) + "\n"


def write_results_doc(run, out) -> Path:
    """Write the page and copy the run's Figures 4 and 5 beside it (img/)."""
    run, out = Path(run), Path(out)
    text = results_markdown(run)
    for key in ("figure4", "figure5"):
        for figure in sorted((run / "figures").glob(f"{key}_*.png")):
            dataset = figure.stem.split("_", 1)[1]
            target = out.parent / "img" / f"results-{key}-{dataset}.png"
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(figure, target)
    write_atomically({out: lambda temp: Path(temp).write_text(text, encoding="utf-8")})
    return out
