"""The Slurm profile for real: a single-node cluster on this machine
(.ci/slurm-setup.sh), an ``mlflow server`` over http, and the smoke config
submitted job by job through snakemake-executor-plugin-slurm with
``--workflow-profile workflow/profiles/slurm``.

Skipped only where no cluster can be had: not root (the set-up script installs
packages and starts daemons), or Slurm is not installed and the set-up script
cannot install it. The cluster is left running afterwards (the script is
idempotent, so the next run reuses it); the mlflow server is stopped.
"""

from __future__ import annotations

import importlib.util
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
import yaml
import yte

from test_registry import _expected_model_count  # tests/ is on pytest's sys.path

from transdyn.core.config import load_config

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
SNAKEMAKE = str(BIN / "snakemake")
MLFLOW = str(BIN / "mlflow")
SMOKE = REPO / "workflow" / "config" / "smoke.yaml"
PROFILE = REPO / "workflow" / "profiles" / "slurm"
SETUP = REPO / ".ci" / "slurm-setup.sh"
# The smoke DAG is 105 Slurm jobs; each starts Snakemake twice (the plugin's job
# step, then the job under srun), about 11 s of CPU before the job's own work.
# Measured on 2 cores shared with other work: 19.5 minutes.
RUN_TIMEOUT_S = 2700
SERVER_TIMEOUT_S = 300  # mlflow server takes ~20 s idle, minutes on a loaded machine

RULES = ["acquire", "twin", "split", "split_block", "normalize", "data_figures", "manifest", "track", "evaluate",
         "rollout", "shift", "aggregate", "train_linear", "train_linear_sgd", "train_nn", "train_nn_ensemble", "train_svgp",
         "train_eql", "train_sysid_cad", "train_sysid_ls", "train_sysid_lmi"]
#: the Snakefile's localrules that run jobs: beside snakemake, never submitted (one job each)
LOCAL_RULES = ["manifest", "track", "aggregate"]
SUBMITTED = re.compile(r"Job \d+ has been submitted with SLURM jobid (\d+) \(log: (\S+)\)")

pytestmark = [pytest.mark.slurm, pytest.mark.workflow]


# ------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def cluster() -> None:
    """A single-node cluster, set up (or found running) by .ci/slurm-setup.sh."""
    if os.geteuid() != 0:
        pytest.skip("needs root: .ci/slurm-setup.sh installs slurm-wlm/munge and starts the daemons")
    had_slurm = shutil.which("sbatch") is not None
    proc = subprocess.run(["bash", str(SETUP)], capture_output=True, text=True, timeout=900)
    output = proc.stdout + proc.stderr
    if proc.returncode != 0:
        if not had_slurm and shutil.which("sbatch") is None:
            pytest.skip(f"Slurm is not installed and .ci/slurm-setup.sh could not install it:\n{output[-2000:]}")
        pytest.fail(f".ci/slurm-setup.sh failed:\n{output[-3000:]}")
    if importlib.util.find_spec("snakemake_executor_plugin_slurm") is None:
        pytest.fail("snakemake-executor-plugin-slurm is missing: make venv (envs/requirements.lock pins it)")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop_group(proc: subprocess.Popen) -> None:
    """Stop a process started with start_new_session=True and all its children."""
    if proc.poll() is not None:
        return
    for sig, wait_s in ((signal.SIGTERM, 20), (signal.SIGKILL, 10)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait_s)
            return
        except subprocess.TimeoutExpired:
            continue


@pytest.fixture(scope="module")
def mlflow_server(tmp_path_factory):
    """An ``mlflow server`` on 127.0.0.1 (sqlite backend, file artifacts): its URI."""
    root = tmp_path_factory.mktemp("mlflow_server")
    port = _free_port()
    uri = f"http://127.0.0.1:{port}"
    log = open(root / "server.log", "w")
    proc = subprocess.Popen(
        [MLFLOW, "server", "--backend-store-uri", f"sqlite:///{root}/mlflow.db",
         "--default-artifact-root", (root / "artifacts").as_uri(),
         "--host", "127.0.0.1", "--port", str(port), "--workers", "1"],
        stdout=log, stderr=subprocess.STDOUT, start_new_session=True, cwd=root)
    try:
        deadline = time.monotonic() + SERVER_TIMEOUT_S
        while True:
            if proc.poll() is not None:
                pytest.fail(f"mlflow server exited ({proc.returncode}):\n{(root / 'server.log').read_text()[-3000:]}")
            try:
                with urllib.request.urlopen(f"{uri}/health", timeout=5) as response:
                    if response.status == 200:
                        break
            except OSError:
                pass
            if time.monotonic() > deadline:
                pytest.fail(f"mlflow server not healthy after {SERVER_TIMEOUT_S}s:\n"
                            f"{(root / 'server.log').read_text()[-3000:]}")
            time.sleep(2)
        yield uri
    finally:
        _stop_group(proc)
        log.close()


def _snakemake_slurm(workdir: Path, name: str, env: dict, *args: str) -> tuple[subprocess.CompletedProcess, str]:
    """Run snakemake with the Slurm profile, its output in <workdir>/../<name>.log;
    on a timeout cancel what it submitted."""
    log_path = workdir.parent / f"{name}.log"
    cmd = [SNAKEMAKE, "--workflow-profile", str(PROFILE), "--configfile", str(SMOKE),
           "--directory", str(workdir), "-s", str(REPO / "Snakefile"), *args]
    with open(log_path, "w") as log:
        try:
            proc = subprocess.run(cmd, cwd=workdir, env=env, stdout=log, stderr=subprocess.STDOUT,
                                  text=True, timeout=RUN_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            ids = [m.group(1) for m in SUBMITTED.finditer(log_path.read_text())]
            if ids:
                subprocess.run(["scancel", *ids], check=False)
            pytest.fail(f"{' '.join(cmd)} ran past {RUN_TIMEOUT_S}s:\n{log_path.read_text()[-3000:]}")
    text = log_path.read_text()
    if proc.returncode != 0:
        pytest.fail(f"{' '.join(cmd)} failed ({proc.returncode}):\n{text[-5000:]}")
    return proc, text


def _environment(**extra: str) -> dict:
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("SLURM_", "TRANSDYN_SLURM_")) and k != "MLFLOW_TRACKING_URI"}
    env.update(extra)
    return env


@pytest.fixture(scope="module")
def slurm_smoke(cluster, mlflow_server, tmp_path_factory):
    """The whole smoke DAG through Slurm, tracking to the server via
    MLFLOW_TRACKING_URI: (workdir, snakemake's log, elapsed seconds)."""
    workdir = tmp_path_factory.mktemp("slurm_smoke")
    start = time.monotonic()
    _, text = _snakemake_slurm(workdir, "smoke", _environment(MLFLOW_TRACKING_URI=mlflow_server))
    return workdir, text, time.monotonic() - start


# ------------------------------------------------------------------ helpers


def _expected_models() -> list[str]:
    """Model keys the smoke config must produce, from the library's own grid."""
    from transdyn.core.config import load_config
    from transdyn.plan import model_keys

    return sorted(key.path for key in model_keys(load_config(SMOKE)))


def _expected_errors() -> list[str]:
    """Keys of every errors file and MLflow run: the models' and their recursive rollouts'."""
    from transdyn.core.config import load_config
    from transdyn.plan import recursive_keys

    return sorted(_expected_models() + [key.path for key, _ in recursive_keys(load_config(SMOKE))])


def _submissions(text: str) -> dict[str, str]:
    """{slurm job id: rule} of every job snakemake submitted (rule from its log path)."""
    out = {}
    for match in SUBMITTED.finditer(text):
        rule = re.search(r"/slurm_logs/rule_([A-Za-z0-9_]+)/", match.group(2))
        out[match.group(1)] = rule.group(1) if rule else "?"
    return out


def _parsed_profile(env: dict) -> dict:
    """The profile as snakemake reads it (YTE-templated) with exactly these TRANSDYN_SLURM_* set."""
    saved = {k: os.environ.pop(k) for k in list(os.environ) if k.startswith("TRANSDYN_SLURM_")}
    os.environ.update(env)
    try:
        return yte.process_yaml((PROFILE / "config.yaml").read_text(), require_use_yte=True)
    finally:
        for k in env:
            os.environ.pop(k, None)
        os.environ.update(saved)


def _profile_resources() -> tuple[dict, dict]:
    """(default-resources, set-resources) of the profile, as a CPU-only cluster sees them."""
    profile = _parsed_profile({})
    return profile["default-resources"], profile["set-resources"]


def _minutes(limit: str) -> int:
    """Slurm's [D-]HH:MM:SS (or MM:SS) time limit in minutes."""
    days, _, clock = limit.rpartition("-")
    parts = [int(x) for x in clock.split(":")]
    while len(parts) < 3:
        parts.insert(0, 0)
    h, m, s = parts
    return (int(days) if days else 0) * 1440 + h * 60 + m + (1 if s else 0)


# ------------------------------------------------------------------ tests


def test_every_job_went_through_slurm(slurm_smoke):
    workdir, text, elapsed = slurm_smoke
    print(f"smoke DAG through Slurm: {elapsed:.0f} s")
    jobs = _submissions(text)
    stats = re.search(r"^total\s+(\d+)$", text, re.MULTILINE)
    assert stats, "no job stats in snakemake's log"
    # every job but the target rule `all` (which runs nothing) and the localrules was an sbatch submission
    assert len(jobs) == int(stats.group(1)) - 1 - len(LOCAL_RULES), (len(jobs), stats.group(1))
    submitted = sorted(set(RULES) - set(LOCAL_RULES))
    assert sorted(set(jobs.values())) == submitted
    logs = workdir / ".snakemake" / "slurm_logs"
    for rule in submitted:
        files = list((logs / f"rule_{rule}").rglob("*.log"))
        assert files, rule
    for job_id, rule in jobs.items():
        log = next((logs / f"rule_{rule}").rglob(f"{job_id}.log"))
        body = log.read_text()
        assert f"rule {rule}:" in body and "1 of 1 steps (100%) done" in body, log


def test_profile_resources_reach_sbatch(slurm_smoke):
    """CPUs, memory and time limit of the jobs Slurm still lists (finished jobs
    stay in squeue for MinJobAge = 600 s) are the profile's per-rule values."""
    _, text, _ = slurm_smoke
    jobs = _submissions(text)
    defaults, per_rule = _profile_resources()
    out = subprocess.run(["squeue", "--states=all", "--noheader", "--format=%i|%C|%m|%l|%T"],
                         capture_output=True, text=True, check=True).stdout
    checked = set()
    for line in out.splitlines():
        job_id, cpus, mem, limit, state = line.split("|")
        if job_id not in jobs:
            continue
        rule = jobs[job_id]
        want = {**defaults, **per_rule.get(rule, {})}
        assert state == "COMPLETED", (job_id, rule, state)
        assert int(cpus) == want["cpus_per_task"], (rule, cpus)
        # mem_mb is "<base> * attempt": a retried job asks for twice as much
        assert mem in {f"{eval(str(want['mem_mb']), {'attempt': a})}M" for a in (1, 2)}, (rule, mem)
        assert _minutes(limit) == want["runtime"], (rule, limit)
        assert per_rule.get(rule, {}).get("gpu", 0) == 0  # no GPU asked of a CPU-only cluster
        checked.add(rule)
    assert {"train_nn", "evaluate"} <= checked, checked


def test_outputs_match_the_local_smoke_run(slurm_smoke):
    workdir, _, _ = slurm_smoke
    expected = _expected_models()
    assert len(expected) == _expected_model_count(load_config(SMOKE))   # from the grid, not a number
    for key in expected:
        assert (workdir / "results/emulator/models" / key / "method.json").exists(), key
        assert (workdir / "results/emulator/errors" / f"{key}.npz").exists(), key
    for name in ("figure2_Sines.png", "twin_overlay_Sines.png", "figure4_Sines.png", "figure5_Sines.png"):
        assert (workdir / "results/emulator/figures" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    for name in ("summary", "transfer_gap", "average_ranks", "rank_correlation"):
        table = (workdir / "results/emulator/tables" / f"{name}.csv").read_text()
        assert len(table.splitlines()) > 1, name
    html = (workdir / "results/emulator/report.html").read_text()
    assert "lab emulator" in html and "data:image/png;base64," in html
    for rule in RULES:
        assert any((workdir / "results/emulator/logs" / rule).iterdir()), rule
        assert any((workdir / "results/emulator/benchmarks" / rule).iterdir()), rule


def test_mlflow_server_has_one_finished_run_per_model(slurm_smoke, mlflow_server):
    from mlflow.tracking import MlflowClient

    workdir, _, _ = slurm_smoke
    # MLFLOW_TRACKING_URI reached every Slurm job: nothing fell back to the local sqlite store
    assert not (workdir / "results/mlflow/mlflow.db").exists()
    tracked = yaml.safe_load((workdir / "results/emulator/mlflow/runs.json").read_text())
    assert tracked["uri"] == mlflow_server
    client = MlflowClient(mlflow_server)
    experiment = client.get_experiment_by_name("transdyn-emulator-Sines")
    runs = client.search_runs([experiment.experiment_id], max_results=5000)
    model_runs = [r for r in runs if r.data.tags.get("transdyn.run_type") == "model"]
    assert sorted(r.data.tags["transdyn.key"] for r in model_runs) == _expected_errors()
    for run in model_runs:
        assert run.info.status == "FINISHED", run.data.tags["transdyn.key"]
        assert "test_iid.mae.angle" in run.data.metrics and "validation_score" in run.data.metrics
        names = {a.path for a in client.list_artifacts(run.info.run_id)}
        assert {"model", "errors", "training_log"} <= names, names
    assert sum(r.data.tags.get("transdyn.run_type") == "report" for r in runs) == 1


def test_tracking_uri_from_config_reaches_slurm_jobs(slurm_smoke, mlflow_server):
    """Where a site strips the environment: tracking.uri on the command line
    travels with each job (here with MLFLOW_TRACKING_URI unset)."""
    workdir, _, _ = slurm_smoke
    tracked = workdir / "results/emulator/mlflow/runs.json"
    before = yaml.safe_load(tracked.read_text())["runs"]
    tracked.unlink()
    overlay = f'tracking={{uri: "{mlflow_server}", ui: "{mlflow_server}"}}'
    _, text = _snakemake_slurm(workdir, "config_uri", _environment(), "--config", overlay, "--until", "track")
    assert set(_submissions(text).values()) == {"track"}
    after = yaml.safe_load(tracked.read_text())
    assert after["uri"] == mlflow_server
    assert after["runs"] == before   # every record was already logged: no run replaced
    assert not (workdir / "results/mlflow/mlflow.db").exists()



def test_gpu_request_is_opt_in(cluster):
    """No GPU is asked for unless TRANSDYN_SLURM_GPUS says so: sbatch refuses a
    GPU job on a cluster without GPUs (like this test node)."""
    gpu_rules = {"train_nn", "train_nn_ensemble", "train_eql", "train_svgp"}
    plain = _parsed_profile({})
    assert all(plain["set-resources"][r]["gpu"] == 0 for r in gpu_rules)
    assert "slurm_partition" not in plain["default-resources"]
    gpu = _parsed_profile({"TRANSDYN_SLURM_GPUS": "1", "TRANSDYN_SLURM_PARTITION": "cpu",
                           "TRANSDYN_SLURM_GPU_PARTITION": "gpu"})
    for rule, resources in gpu["set-resources"].items():
        if rule in gpu_rules:
            assert resources["gpu"] == 1 and resources["slurm_partition"] == "'gpu'", rule
        else:
            assert "gpu" not in resources and "slurm_partition" not in resources, rule
    assert gpu["default-resources"]["slurm_partition"] == "'cpu'"
    refused = subprocess.run(["sbatch", "--test-only", "--gpus=1", "--wrap", "true"],
                             capture_output=True, text=True)
    assert refused.returncode != 0, refused.stdout + refused.stderr
