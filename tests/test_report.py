"""report.html's pieces: number formatting, units, interactive tables, the
table of contents and the captions (the browser side: tests/test_browser.py)."""

import math
import re

import numpy as np
import pandas as pd
import pytest

from transdyn.reporting.report import (COLLAPSE_ROWS, caption_text, format_number, si_scale,
                                        split_by_error_type, table_html, write_report)


@pytest.mark.parametrize("value,text", [
    (0.1121, "0.112"), (11.21, "11.2"), (112.1, "112"), (1234.5, "1234"), (2.5, "2.50"),
    (0.09996, "0.100"), (999.7, "1000"), (-0.00123, "-0.00123"), (0.001, "0.00100"),
    (1.21e-9, "1.21e-09"), (2.5e6, "2.50e+06"), (0.0, "0"), (7, "7"), (np.int64(12), "12"),
    (math.inf, "inf"), (-math.inf, "-inf"), (math.nan, "nan"), (None, ""), (True, "True"),
])
def test_format_number(value, text):
    assert format_number(value) == text


def test_si_scale_puts_the_median_between_1_and_1000():
    # angle errors around 1e-4 rad: a sysid zero and an outlier do not decide the unit
    assert si_scale([0.0, 1.1e-4, 2.0e-4, 3e-4, 5.0], "rad") == (pytest.approx(1e6), "\u00b5rad")
    assert si_scale([2e-3, 4e-3, np.inf], "rad/s") == (pytest.approx(1e3), "mrad/s")
    assert si_scale([12.0, 40.0], "Nm") == (1.0, "Nm")
    assert si_scale([3e-16], "Nm") == (pytest.approx(1e12), "pNm")      # clipped to the smallest prefix
    assert si_scale([0.5, 0.7], "") == (1.0, "")                       # dimensionless: as it is
    assert si_scale([np.nan, 0.0], "rad") == (1.0, "rad")              # nothing to scale by


def _rows(html: str) -> list[list[tuple[str | None, str]]]:
    """(data-sort, text) of every cell, row by row."""
    body = html[html.index("<tbody>"):]
    return [[(sort, text) for sort, text in re.findall(r"<td(?: data-sort='([^']*)')?[^>]*>(.*?)</td>", row)]
            for row in re.findall(r"<tr>(.*?)</tr>", body)]


def test_table_html_scales_errors_keeps_raw_values_and_has_no_index():
    df = pd.DataFrame({"label": ["nn-his1", "sysid-cad"], "p": [10, 10], "mean": [1.121e-4, 0.0],
                       "ratio": [1.5, np.nan], "tail_improvement": [0.25, np.inf]}, index=[7, 8])
    html = table_html(df, error_unit="rad")
    headers = re.findall(r"<th\b[^>]*>(.*?)</th>", html)
    assert headers == ["label", "horizon p [steps]", "mean [\u00b5rad]", "ratio transfer / iid",
                       "tail improvement [%]"]
    assert _rows(html) == [
        [("", "nn-his1"), ("10.0", "10"), ("0.0001121", "112"), ("1.5", "1.50"), ("0.25", "25.0")],
        [("", "sysid-cad"), ("10.0", "10"), ("0.0", "0"), ("NaN", "\u2013"), ("Infinity", "inf")]]
    assert ">7<" not in html and ">8<" not in html          # no pandas row numbers
    assert "<details>" not in html and "data-rows='2'" in html


def test_table_html_collapses_long_tables_and_escapes_text():
    long = pd.DataFrame({"note": ["<b>x</b>"] * (COLLAPSE_ROWS + 1)})
    html = table_html(long)
    assert html.startswith("<details><summary>16 rows (click to show or hide)") and html.endswith("</details>")
    assert "&lt;b&gt;x&lt;/b&gt;" in html and "<b>x</b>" not in html
    assert "<details>" not in table_html(long.head(COLLAPSE_ROWS))


def test_table_html_colours_verdicts():
    html = table_html(pd.DataFrame({"id": ["a", "b"], "verdict": ["holds", "does not hold"]}))
    assert "<td class='verdict holds'>holds</td>" in html and "<td class='verdict fails'>does not hold</td>" in html


def test_split_by_error_type_gives_one_unit_per_table():
    df = pd.DataFrame({"label": ["a", "a", "a"], "error_type": ["torque", "angle", "velocity"], "mean": [1, 2, 3]})
    parts = split_by_error_type(df)
    assert [(t, u, rows["mean"].tolist(), list(rows.columns)) for t, rows, u in parts] == [
        ("angle", "rad", [2], ["label", "mean"]), ("velocity", "rad/s", [3], ["label", "mean"]),
        ("torque", "Nm", [1], ["label", "mean"])]
    assert split_by_error_type(df.drop(columns="error_type"))[0][0] is None
    with pytest.raises(ValueError, match=r"error types \['jerk'\]: no unit known"):
        split_by_error_type(df.assign(error_type="jerk"))


def test_caption_text_drops_rst_markup():
    rst = "Budget: **smoke**; ``emulator`` means\nthe lab emulator.\n"
    assert caption_text(rst) == "Budget: smoke; emulator means the lab emulator."


def test_report_has_contents_how_to_read_captions_and_its_script(tmp_path):
    summary = pd.DataFrame({"label": ["nn-his1"] * 2, "error_type": ["angle", "velocity"],
                            "mean": [2e-4, 3e-2]})
    context = dict(budget="smoke", data_source="edmond", rank_correlation=None, git_commit="abc",
                   table_captions={"Summary": "Mean per label."}, figure_captions={})
    text = write_report(tmp_path / "r.html", {"Summary": summary}, {}, context).read_text(encoding="utf-8")
    toc = text[text.index("<nav class='toc'"):text.index("</nav>")]
    assert re.findall(r"href='#([^']+)'", toc) == ["how-to-read-this-report", "rank-correlation-kendall",
                                                   "tables", "summary"]
    for anchor in re.findall(r"href='#([^']+)'", toc):
        assert f"id='{anchor}'" in text, anchor
    assert text.index("<nav") < text.index("How to read this report</h2>") < text.index("Summary</h3>")
    assert "mean absolute difference" in text and "bootstrap" in text
    section = text[text.index("<section id='summary'>"):]
    assert section.index("Mean per label.") < section.index("<h4>angle errors</h4>") < section.index(
        "mean [\u00b5rad]") < section.index("<h4>velocity errors</h4>") < section.index("mean [mrad/s]")
    assert "<script>" in text and "data-report-js" in text and "<script src" not in text   # inline: works offline


def test_every_output_is_declared_once_with_its_caption():
    from transdyn.core.revision import REPO_ROOT
    from transdyn.reporting import outputs

    keys = [o.key for o in outputs.OUTPUTS]
    assert len(set(keys)) == len(keys) and len({o.path for o in outputs.OUTPUTS}) == len(keys)
    folder = REPO_ROOT / outputs.CAPTION_FOLDER
    captioned = {o.caption for o in outputs.OUTPUTS if o.caption}
    assert captioned == {p.name for p in folder.glob("*.rst")} - {"workflow.rst"}   # each file someone's
    assert all(o.title for o in outputs.tables() if o.key not in ("findings", "rank_correlation"))
    assert outputs.paths("R", ["Sines", "GPs"])["figure4"] == {"Sines": "R/figures/figure4_Sines.png",
                                                                "GPs": "R/figures/figure4_GPs.png"}
    assert outputs.paths("R", ["Sines"])["ranks"] == "R/tables/average_ranks.csv"
    assert set(outputs.paths("R", ["Sines"], "data_figures")) == {"figure2", "twin_overlay"}
    assert outputs.BY_KEY["figure4"].heading("GPs") == "Figure 4 (GPs)"


def test_budget_section_is_a_table_per_method_beside_the_paper_s_values(tmp_path):
    """The smoke budget against the paper's (config.yaml with paper.yaml over it),
    row by row for nn: its own value, the paper's, and whether it is trimmed."""
    from transdyn.core.config import load_config
    from transdyn.reporting.report import budget_hyperparameters, budget_notes

    config = load_config("workflow/config/smoke.yaml")
    table = budget_hyperparameters(config)
    assert list(table["method"].unique()) == list(config["methods"])
    nn = table[table["method"] == "nn"].set_index("hyper-parameter")
    assert nn.loc["patience", ["value", "paper", "trimmed"]].tolist() == ["5", "40", "yes"]
    assert nn.loc["grid.units", ["value", "paper"]].tolist() == ["[128]", "[64, 128, 256, 512]"]
    assert nn.loc["batch_size", ["value", "paper", "trimmed"]].tolist() == ["512", "512", ""]
    sgd = table[table["method"] == "linear-sgd"].set_index("hyper-parameter")
    assert sgd.loc["lr", ["value", "paper"]].tolist() == [str(config["methods"]["linear-sgd"]["hyperparameters"]["lr"]),
                                                          "0.001"]
    assert (table["trimmed"] == "yes").equals(table["value"] != table["paper"])
    context = dict(budget="smoke", data_source="emulator", rank_correlation=None, git_commit="abc",
                   budget_notes=budget_notes(config), budget_hyperparameters=table)
    text = write_report(tmp_path / "r.html", {}, {}, context).read_text(encoding="utf-8")
    section = text[text.index("What this budget trims"):]
    assert section.index("<h4>linear</h4>") < section.index("<h4>nn</h4>")
    assert "{&quot;" not in section and '{"' not in section      # no JSON dicts any more
    assert "<th title='hyper-parameter'>" in section and "<th title='paper'>" in section
