"""Mutants that mutmut does not make, run by `make mutation` beside it.

mutmut 3 mutates the bodies of undecorated functions only: a module-level
constant (the findings' thresholds, the reliability levels) and a decorated
member (the ``@property`` sizes of Windows) are never changed by it; and it
changes one token at a time, where a realistic slip changes an expression
(a one-sided interval, a p-value without its +1). The survivors of a
review's 44 such hand mutations are kept here, so that each stays killed. Each
mutant here replaces one exact piece of one module's text (it must occur
exactly once), runs its tests against a copy of src/ holding the change, and
counts as killed when they fail (or cannot even import).

    .venv/bin/python tests/mutation_hand.py [results.json]

writes {mutant id: {"module", "killed", "seconds", "change"}} to results.json
(default: mutants/hand.json), which tests/mutation_scores.py adds to the
module's score.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SRC = REPO / "src"

FINDINGS_TESTS = ("tests/test_findings.py", "tests/test_properties_statistics.py")
WINDOWS_TESTS = ("tests/test_windows.py", "tests/test_properties.py", "tests/test_normalization.py")
METRICS_TESTS = ("tests/test_metrics.py", "tests/test_calibration.py", "tests/test_evaluate.py")
RANKINGS_TESTS = ("tests/test_rankings.py", "tests/test_properties_statistics.py", "tests/test_aggregate.py")
LINEAR_TESTS = ("tests/test_linear.py", "tests/test_convergence.py")
BASE_TESTS = ("tests/test_save_load.py", "tests/test_evaluate.py", "tests/test_linear.py")


@dataclass(frozen=True)
class Mutant:
    """module: its path under src/; old -> new: the change; tests: the files
    run against it."""

    module: str
    old: str
    new: str
    tests: tuple[str, ...]


def _findings(old: str, new: str) -> Mutant:
    return Mutant("transdyn/evaluation/findings.py", old, new, FINDINGS_TESTS)


def _windows(old: str, new: str) -> Mutant:
    return Mutant("transdyn/data/windows.py", old, new, WINDOWS_TESTS)


MUTANTS = {
    # the findings' thresholds (module-level constants)
    "findings.A2_SIM_MAX": _findings("A2_SIM_MAX = 0.01", "A2_SIM_MAX = 0.1"),
    "findings.A2_REAL_FACTOR": _findings("A2_REAL_FACTOR = 2.0", "A2_REAL_FACTOR = 1.0"),
    "findings.TREND_MIN_FRACTION": _findings("TREND_MIN_FRACTION = 0.9", "TREND_MIN_FRACTION = 0.5"),
    "findings.BEST_MIN_PROBABILITY": _findings("BEST_MIN_PROBABILITY = 0.95", "BEST_MIN_PROBABILITY = 0.5"),
    "findings.D1_MIN_RATIO": _findings("D1_MIN_RATIO = 1.2", "D1_MIN_RATIO = 1.0"),
    "findings.D1_MIN_FRACTION": _findings("D1_MIN_FRACTION = 0.9", "D1_MIN_FRACTION = 0.5"),
    "findings.N_PERMUTATIONS": _findings("N_PERMUTATIONS = 9999", "N_PERMUTATIONS = 99"),
    # the sizes of eq. (1)'s windows (@property members)
    "windows.n": _windows("return self.n_rollouts * self.starts.size", "return self.starts.size"),
    "windows.input_dim.averaged": _windows("return N_ACT + N_OBS + (N_ACT if p > 1 else 0)",
                                           "return N_ACT + N_OBS + N_ACT"),
    "windows.input_dim.raw": _windows("return h * N_ACT + h * N_OBS + (p - 1) * N_ACT",
                                      "return h * N_ACT + h * N_OBS + p * N_ACT"),
    "windows.index": _windows("return np.stack(self._rollout_and_t(np.arange(self.n)), axis=1)",
                              "return np.stack(self._rollout_and_t(np.arange(self.n))[::-1], axis=1)"),
    # the survivors of the review's hand mutations (each was once missed by every test)
    "rankings.gap_interval_one_sided": Mutant(
        "transdyn/evaluation/rankings.py", 'out["interval_excludes_0"] = (out["low"] > 0) | (out["high"] < 0)',
        'out["interval_excludes_0"] = out["low"] > 0', RANKINGS_TESTS),
    "inference.sampled_p_without_plus_one": Mutant(   # the paired difference's p-value (rankings)
        "transdyn/evaluation/inference.py", "return (reached + 1) / (int(n_samples) + 1)",
        "return reached / int(n_samples)", RANKINGS_TESTS),
    "rankings.tie_break_ignores_transfer": Mutant(
        "transdyn/evaluation/rankings.py", 'return ranks.sort_values(["iid_rank", "transfer_rank"])',
        'return ranks.sort_values(["iid_rank"])', RANKINGS_TESTS),
    "findings.a2_worse_half_off_by_one": _findings("half = (len(ranks) + 1) / 2", "half = len(ranks) / 2"),
    "linear.sgd_keeps_the_last_weights": Mutant(
        "transdyn/methods/linear.py", "        self.weights_ = best_weights\n",
        "        self.weights_ = average.weights.copy()\n", LINEAR_TESTS),
    "linear.jitter_escalates_x100": Mutant(
        "transdyn/methods/linear.py", "jitter = max(jitter * 10.0, 1e-15)", "jitter = max(jitter * 100.0, 1e-15)",
        LINEAR_TESTS),
    "base.validation_score_against_y_t": Mutant(
        "transdyn/methods/base.py", "- validation.targets(np.arange(validation.n))",
        "- validation.current(np.arange(validation.n))", BASE_TESTS),
    "base.predict_windows_skips_rows": Mutant(
        "transdyn/methods/base.py",
        "            chunk = rows[lo : lo + batch_size]\n            out[lo : lo + chunk.size]",
        "            chunk = rows[lo + 1 : lo + batch_size]\n            out[lo : lo + chunk.size]", BASE_TESTS),
    "evaluate.zero_variance_accepted": Mutant(
        "transdyn/evaluation/evaluate.py", "bad = ~np.all(np.isfinite(var) & (var > 0), axis=1)",
        "bad = ~np.all(np.isfinite(var) & (var >= 0), axis=1)", METRICS_TESTS),
    "metrics.coverage_at_ppf_of_the_level": Mutant(
        "transdyn/evaluation/metrics.py", "z = ndtri(0.5 + 0.5 * float(level))", "z = ndtri(float(level))",
        METRICS_TESTS),
    "metrics.sharpness_as_the_variance": Mutant(
        "transdyn/evaluation/metrics.py", "return np.sqrt(variance).mean(axis=1)", "return variance.mean(axis=1)",
        METRICS_TESTS),
    # the reliability diagram's levels (a module-level tuple)
    "metrics.RELIABILITY_LEVELS": Mutant("transdyn/evaluation/metrics.py", "0.45, 0.55,", "0.5, 0.55,",
                                         METRICS_TESTS),
}


def run(name: str, mutant: Mutant) -> dict:
    """Apply mutant to a copy of src/, run its tests there; killed if they fail."""
    with tempfile.TemporaryDirectory(prefix="transdyn-hand-mutant-") as tmp:
        copy = Path(tmp) / "src"
        shutil.copytree(SRC, copy, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
        target = copy / mutant.module
        text = target.read_text()
        if text.count(mutant.old) != 1:
            raise ValueError(f"mutant {name}: {mutant.old!r} occurs {text.count(mutant.old)} times in "
                             f"src/{mutant.module}, expected once (update tests/mutation_hand.py)")
        target.write_text(text.replace(mutant.old, mutant.new))
        start = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *mutant.tests],
                              cwd=REPO, env={**os.environ, "PYTHONPATH": str(copy)}, capture_output=True, text=True)
    return {"module": f"src/{mutant.module}", "killed": proc.returncode != 0,
            "seconds": round(time.perf_counter() - start, 1), "change": f"{mutant.old} -> {mutant.new}"}


def main(argv: list[str]) -> int:
    out = Path(argv[0]) if argv else REPO / "mutants" / "hand.json"
    results = {}
    for name, mutant in MUTANTS.items():
        results[name] = run(name, mutant)
        print(f"{name}: {'killed' if results[name]['killed'] else 'SURVIVED'} ({results[name]['seconds']} s)",
              flush=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
