"""transdyn as a package: the wheel installs and works away from the checkout."""

from __future__ import annotations

import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _venv_with_the_lock(path: Path) -> tuple[Path, Path]:
    """A fresh venv whose packages are the lock's, without transdyn: the
    checkout venv's site-packages as a plain path (so its .pth files, the
    editable install among them, are not processed). (python, site-packages)"""
    subprocess.run([sys.executable, "-m", "venv", str(path)], check=True, timeout=120)
    python = path / "bin" / "python"
    site = Path(subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               capture_output=True, text=True, check=True).stdout.strip())
    (site / "lock_packages.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return python, site


def test_the_wheel_installs_and_runs_outside_the_checkout(tmp_path):
    """Build the wheel, install it into a fresh venv whose other packages are
    the lock's, then from
    outside the checkout run `transdyn --help` and load the default config,
    which must come from the installed package data."""
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
                    "-w", str(wheels), str(ROOT)], check=True, capture_output=True, timeout=300)
    (wheel,) = wheels.glob("transdyn-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert {"transdyn/configs/config.yaml", "transdyn/configs/config.schema.yaml",
            "transdyn/reporting/templates/report.html.j2", "transdyn/reporting/templates/report.js"} <= set(names)

    venv = tmp_path / "venv"
    python, site = _venv_with_the_lock(venv)
    subprocess.run([str(python), "-m", "pip", "install", "--quiet", "--no-deps", "--no-index", str(wheel)],
                   check=True, capture_output=True, timeout=300)
    # the declared dependency ranges hold for the lock's versions
    check = subprocess.run([str(python), "-m", "pip", "check"], capture_output=True, text=True, timeout=120)
    assert "transdyn" not in check.stdout, check.stdout

    outside = tmp_path / "elsewhere"
    outside.mkdir()
    helped = subprocess.run([str(venv / "bin" / "transdyn"), "--help"], cwd=outside, capture_output=True,
                            text=True, timeout=120)
    assert helped.returncode == 0 and "results-doc" in helped.stdout, helped.stderr
    code = ("import transdyn, transdyn.core.config as c; cfg = c.load_config(); "
            "print(transdyn.__file__); print(c.DEFAULT_CONFIG); print(cfg['budget'], cfg['layout']['n_test']); "
            "import pandas, transdyn.reporting.report as r; print(r.table_html(pandas.DataFrame({'a': [1]})))")
    lines = subprocess.run([str(python), "-c", code], cwd=outside, capture_output=True, text=True,
                           check=True, timeout=120).stdout.splitlines()
    assert lines[0].startswith(str(site)) and lines[1].startswith(str(site)), lines
    assert not Path(lines[1]).is_symlink()
    assert lines[2] == "default 9"
    assert lines[3].startswith("<table class='data' data-rows='1'>")   # report.html's templates, installed


def test_a_job_in_an_environment_without_the_package_imports_the_checkouts(tmp_path):
    """What Snakemake's conda env (the lock's packages, not transdyn) gives a
    job: workflow/scripts/stage.py falls back to the checkout's src/. The
    job stand-in names no rule with a stage, so the imported run_job refuses it."""
    python, _ = _venv_with_the_lock(tmp_path / "venv")
    code = ("import types; job = types.SimpleNamespace(rule='no_such_rule', resources={}, threads=1, "
            f"scriptdir={str(ROOT / 'workflow' / 'scripts')!r}); "
            f"source = open({str(ROOT / 'workflow' / 'scripts' / 'stage.py')!r}).read(); "
            "exec(compile(source, 'stage.py', 'exec'), {'snakemake': job, '__name__': '__main__'})")
    done = subprocess.run([str(python), "-c", code], cwd=tmp_path, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 1
    assert 'KeyError: "rule no_such_rule: no stage' in done.stderr, done.stderr[-2000:]
    assert f"{ROOT / 'src' / 'transdyn' / 'stages'}" in done.stderr   # the traceback runs through the checkout


def test_the_conda_environment_pins_exactly_the_lock():
    """envs/transdyn.yaml writes the lock out (make conda-env); a lock change
    without it fails here."""
    import yaml

    environment = yaml.safe_load((ROOT / "envs" / "transdyn.yaml").read_text())
    assert environment["dependencies"][:2] == ["python=3.11", "pip"]
    pins = environment["dependencies"][2]["pip"]
    lock = [line.strip() for line in (ROOT / "envs" / "requirements.lock").read_text().splitlines()
            if line.strip() and not line.startswith("#")]
    assert pins == lock and len(pins) > 100
