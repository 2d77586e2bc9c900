"""transdyn as a package: the wheel installs and works away from the checkout."""

from __future__ import annotations

import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_wheel_installs_and_runs_outside_the_checkout(tmp_path):
    """Build the wheel, install it into a fresh venv whose other packages are
    the lock's (the checkout venv's site-packages as a plain path: its .pth
    files, the editable install among them, are not processed), then from
    outside the checkout run `transdyn --help` and load the default config,
    which must come from the installed package data."""
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
                    "-w", str(wheels), str(ROOT)], check=True, capture_output=True, timeout=300)
    (wheel,) = wheels.glob("transdyn-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert {"transdyn/configs/config.yaml", "transdyn/configs/config.schema.yaml"} <= set(names)

    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    site = Path(subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               capture_output=True, text=True, check=True).stdout.strip())
    (site / "lock_packages.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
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
            "print(transdyn.__file__); print(c.DEFAULT_CONFIG); print(cfg['budget'], cfg['layout']['n_test'])")
    lines = subprocess.run([str(python), "-c", code], cwd=outside, capture_output=True, text=True,
                           check=True, timeout=120).stdout.splitlines()
    assert lines[0].startswith(str(site)) and lines[1].startswith(str(site)), lines
    assert not Path(lines[1]).is_symlink()
    assert lines[2] == "default 9"
