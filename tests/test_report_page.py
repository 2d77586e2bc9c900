"""report.html as a whole: two pages written from fixed inputs (every section
and every escaped value, then a nearly empty page) against their recorded
form in tests/data/. The record is the page as a browser parses it, one tag
or text run a line, whitespace aside, so a change of markup, wording or
escaping shows here while re-indenting a template does not.

After a meant change of the page: `.venv/bin/python tests/test_report_page.py`
writes the records anew; read their diff before committing it."""

from __future__ import annotations

import base64
import re
import sys
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from transdyn.evaluation.findings import FAILS, HOLDS, INCONCLUSIVE, UNTESTABLE
from transdyn.reporting.report import COLLAPSE_ROWS, write_report

DATA = Path(__file__).resolve().parent / "data"
#: a 1 x 1 grey PNG: the figures' bytes (the page embeds them as data: URIs)
PNG = base64.b64decode("iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAAAAAA6fptVAAAACklEQVR4nGNoAAAAggCBd81ytgAAAABJRU5ErkJggg==")


class _Tokens(HTMLParser):
    """The parsed page as lines: a tag with its attributes (entities decoded),
    or "= text" with runs of whitespace as one space; the style sheet one
    rule a line, the script one stripped source line a line."""

    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.lines, self._inside = [], None

    def handle_decl(self, decl):
        self.lines.append(f"<!{decl}>")

    def handle_starttag(self, tag, attrs):
        self._inside = tag
        self.lines.append(f"<{tag}" + "".join(f" {name}={value!r}" for name, value in attrs) + ">")

    def handle_endtag(self, tag):
        self._inside = None
        self.lines.append(f"</{tag}>")

    def handle_data(self, data):
        if self._inside == "style":
            rules = re.sub(r"\s+", " ", data).split("}")
            self.lines += [rule.strip() + "}" for rule in rules if rule.strip()]
        elif self._inside == "script":
            self.lines += [line.strip() for line in data.splitlines() if line.strip()]
        else:
            # ASCII whitespace only: &nbsp; stays visible
            text = re.sub(r"[ \t\n\r\f]+", " ", data).strip(" ")
            self.lines += [f"= {text}"] if text else []


def page_lines(text: str) -> list[str]:
    parser = _Tokens()
    parser.feed(text)
    parser.close()
    return parser.lines


def _findings() -> pd.DataFrame:
    """findings()-like rows of both label sets, every verdict, text to escape."""
    rows = [("paper", "a1", "Methods rank alike on <sim> & real", "tau", 0.5, 0.71, 0.52, 0.88, "tau 0.71", HOLDS,
             ""),
            ("paper", "b1", "Errors grow with the horizon", "slope", 0.0, -0.2, -0.5, 0.1, "falls", FAILS,
             "nn-his1 'not converged'"),
            ("paper", "c1", "The best method is nn", "P(best)", 0.5, 0.5, np.nan, np.nan, "nn?", INCONCLUSIVE,
             "a \"model\" decides it"),
            ("all", "a1", "Methods rank alike on <sim> & real", "tau", 0.5, 0.8, 0.6, 0.9, "tau 0.80", HOLDS, ""),
            ("all", "d3", "Transfer reorders the methods", "tau", 0.9, np.nan, np.nan, np.nan, "", UNTESTABLE,
             "one label")]
    columns = ["label_set", "id", "claim", "statistic", "threshold", "estimate", "low", "high", "value",
               "verdict", "note"]
    found = pd.DataFrame(rows, columns=columns)
    found.insert(0, "dataset", "Sines")
    return found


def _tables() -> dict:
    summary = pd.DataFrame({
        "label": ["nn-his1", "sysid-cad", "nn-his1", "sysid-cad", "nn-his1", "nn-his1"],
        "p": [1, 1, 10, 10, 1, 1], "error_type": ["angle", "angle", "angle", "angle", "velocity", "torque"],
        "split_kind": ["iid", "transfer"] * 3, "n_rollouts": [3, 9, 3, 9, 3, 3],
        "mean": [1.121e-4, 0.0, 3.3e-3, np.inf, 2.5e-2, 12.0],
        "median": [1.0e-4, 0.0, 3.1e-3, np.nan, 2.4e-2, 11.5],
        "baseline_mean": [4e-4, 4e-4, 2e-2, 2e-2, 0.3, 40.0]})
    odd = pd.DataFrame({"note": ["<i>raw</i>", "it's \"quoted\" & more", None],
                        "converged": [True, False, np.bool_(True)], "n_groups": [np.int64(4), 7, 0],
                        "ratio": [1.5, np.nan, -np.inf], "tail_improvement": [0.25, np.nan, 1e-9],
                        "verdict": [HOLDS, FAILS, "something else"], "fit_seconds": [0.012, 3.5, 1234.5]})
    long = pd.DataFrame({"label": [f"m{i}" for i in range(COLLAPSE_ROWS + 2)],
                         "gap": np.linspace(1e-3, 2e-3, COLLAPSE_ROWS + 2)})
    return {"Summary": summary, "Odd cells <&>": odd, "Tables": long}   # "Tables": the anchor of its section too


def full_page(tmp_path: Path) -> Path:
    """Every section: preview, emulator box, checksums, findings, budget, tau,
    figures, tables (split by error type, collapsed, escaped), MLflow links, timings."""
    figures = {}
    for name in ("Figure 4 (Sines)", "Figure 5 (Sines) <b>"):
        figures[name] = tmp_path / f"{len(figures)}.png"
        figures[name].write_bytes(PNG)
    hyperparameters = pd.DataFrame(
        {"method": ["linear", "nn", "nn"], "hyper-parameter": ["l2", "patience", "grid.units"],
         "value": ["0.0", "5", "[128]"], "paper": ["0.0", "40", "[64, 128, 256, 512]"], "trimmed": ["", "yes", "yes"]})
    context = dict(
        title="transdyn <smoke> & 'co'", budget="smoke", data_source="emulator", git_commit="0123abc",
        preview_note="Preview: 2 of 3 models are not shown converged (nn 2 of 2) <check>",
        provenance_note="2 files have no pinned checksum: a&b.npz", findings=_findings(),
        budget_notes={"budget": "smoke", "horizons <p>": [1, 10]}, budget_hyperparameters=hyperparameters,
        rank_correlation={"tau": 0.4666, "low": -0.1, "high": 0.9, "n_bootstrap": 200, "n_labels": 6},
        rank_metric="nll & co", figure_captions={"Figure 4 (Sines)": "Mean error per label <and> horizon."},
        table_captions={"Summary": "Mean per label & horizon.", "Odd cells <&>": "Cells 'of every kind'."},
        mlflow_links=[("real/Sines/b0/nn/p10_h1_raw", "http://mlflow.local/#/runs/abc?x=1&y=2"),
                      ("report <run>", "http://mlflow.local/\"r\"")],
        timings=pd.DataFrame({"rule": ["train_nn", "aggregate"], "seconds": [12.5, 0.75],
                              "max_rss_mb": [812.0, 300.25]}))
    return write_report(tmp_path / "full.html", _tables(), figures, context)


def minimal_page(tmp_path: Path) -> Path:
    """Nearly nothing: an unknown source, no title or budget, no findings, an
    empty budget table, the tracking note instead of links."""
    context = dict(data_source="lab-x", git_commit="fedcba9", findings=pd.DataFrame(),
                   budget_hyperparameters=pd.DataFrame(), rank_correlation=None,
                   mlflow_links=[("sim/GPs/b2/linear/p1_h1_avg", "http://x")], tracking_note="tracking was off: <no store>")
    return write_report(tmp_path / "minimal.html", {}, {}, context)


PAGES = {"full": full_page, "minimal": minimal_page}


@pytest.mark.parametrize("name", sorted(PAGES))
def test_the_page_is_the_recorded_one(name, tmp_path):
    written = PAGES[name](tmp_path).read_text(encoding="utf-8")
    expected = (DATA / f"report_{name}.txt").read_text(encoding="utf-8").splitlines()
    assert page_lines(written) == expected


def test_the_record_sees_markup_wording_and_escaping_but_not_indentation():
    assert page_lines("<p class='a'>\n  one   two\n</p>") == ["<p class='a'>", "= one two", "</p>"]
    assert page_lines("<p>&lt;b&gt; &#x27;</p>") != page_lines("<p><b> '</p>")
    assert page_lines("<p>&#x27;&quot;</p>") == page_lines("<p>&#39;&#34;</p>")   # the same characters


if __name__ == "__main__":   # write the records anew (see the module's docstring)
    import tempfile

    DATA.mkdir(exist_ok=True)
    with tempfile.TemporaryDirectory() as folder:
        for page, build in PAGES.items():
            text = build(Path(folder)).read_text(encoding="utf-8")
            (DATA / f"report_{page}.txt").write_text("\n".join(page_lines(text)) + "\n", encoding="utf-8")
    sys.exit(0)
