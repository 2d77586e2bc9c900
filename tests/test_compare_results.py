"""bench/compare_results.py on hand-made trees: identical bytes, the same
numbers apart from times and the commit, and a changed number."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from compare_results import compare, main  # noqa: E402


def _tree(root: Path, error: float, seconds: float, commit: str) -> Path:
    (root / "errors").mkdir(parents=True)
    (root / "logs").mkdir()
    meta = json.dumps({"method": "nn", "evaluate_seconds": seconds, "git_commit": commit, "seeds": {"model": 0}})
    np.savez(root / "errors/a.npz", error=np.array([error, 2.0]), metadata=np.array(meta))
    pd.DataFrame({"label": ["nn"], "error": [error], "fit_seconds": [seconds]}).to_csv(root / "t.csv", index=False)
    (root / "m.json").write_text(json.dumps({"cell": "p1_h1_raw", "fit_started_at": seconds,
                                             "histories": {"training.loss": [[1, error, seconds]]}}))
    (root / "same.txt").write_text("x")
    (root / "logs/job.log").write_text(str(seconds))
    return root


def test_times_and_the_commit_are_ignored_and_a_changed_number_is_not(tmp_path, capsys):
    before = _tree(tmp_path / "before", 0.5, 1.0, "aaa")
    after = _tree(tmp_path / "after", 0.5, 9.0, "bbb")
    result = compare(before, after)
    assert [name for name, _ in result["identical"]] == ["same.txt"]
    assert sorted(name for name, _ in result["same"]) == ["errors/a.npz", "m.json", "t.csv"]
    assert result["differs"] == [] and result["only in"] == []
    assert main([str(before), str(after)]) == 0
    changed = _tree(tmp_path / "changed", 0.5000001, 1.0, "aaa")
    (changed / "extra.txt").write_text("y")
    result = compare(before, changed)
    assert dict(result["differs"]) == {"errors/a.npz": "array error differs",
                                       "m.json": "/histories/training.loss[0][1]: '0.5' != '0.5000001'",
                                       "t.csv": "row 0, column error: 0.5 != 0.5000001"}
    assert result["only in"] == [("extra.txt", "after")]
    assert main([str(before), str(changed)]) == 1
    assert "3 differs, 1 only in" in capsys.readouterr().out
    renamed = _tree(tmp_path / "renamed", 0.5, 1.0, "aaa")
    (renamed / "m.json").write_text((renamed / "m.json").read_text().replace('"cell"', '"setting"'))
    assert main([str(before), str(renamed)]) == 1
    assert main([str(before), str(renamed), "--ignore", "cell", "setting"]) == 0
