"""The workflow's stages: the function each Snakemake rule runs, by name.

Every rule runs workflow/scripts/stage.py, which calls ``run_job``: it
looks the rule's function up in STAGES and calls it with the job's named
inputs, outputs, params and wildcards as keyword arguments (a rule names its
fields after the function's parameters). One hop from a rule to the function
that does its work; each works without Snakemake too (the `transdyn` command
and the tests call them), reads its input files, validates them and writes
its outputs atomically.

    acquire -> twin -> split -> normalize -> train -> evaluate -> track -> aggregate
               data_figures, manifest, split_block, shift, rollout (beside them)

The stages that only adapt a job to the science live in this package:
stages.data (twin, split, split_block, normalize), stages.fitting (train)
and stages.scoring (evaluate, rollout, shift); the others are their
modules' own functions. This module imports none of them: a job imports
only its own stage's module (no pandas or SciPy's statistics for a
training job, no MLflow but for track and aggregate), which saves about a
second per job at the smoke DAG's ~260 jobs.
"""

from __future__ import annotations

import importlib
import inspect

from transdyn.core.grid import typed_wildcards
from transdyn.core.paths import model_dir_key
from transdyn.core.logs import run_logged
from transdyn.core.threads import limit_threads

#: rule name -> "module:function" it runs (train_<method> rules run "train").
#: Imported by name, so a job imports only its own stage's module.
STAGES = {
    "acquire": "transdyn.data.acquire:acquire_recording",
    "twin": "transdyn.stages.data:twin",
    "split": "transdyn.stages.data:split",
    "split_block": "transdyn.stages.data:split_block",
    "normalize": "transdyn.stages.data:normalize",
    "data_figures": "transdyn.reporting.figures:data_figures",
    "manifest": "transdyn.tracking.provenance:write_manifest",
    "train": "transdyn.stages.fitting:train",
    "evaluate": "transdyn.stages.scoring:evaluate",
    "rollout": "transdyn.stages.scoring:rollout",
    "shift": "transdyn.stages.scoring:shift",
    "track": "transdyn.tracking.records:track_models",
    "aggregate": "transdyn.reporting.assemble:aggregate",
}
#: the rules one per method (train_nn, train_sysid_ls, ...) all run STAGES["train"]
TRAIN_PREFIX = "train_"


def stage_of(rule: str):
    """The function rule `rule` runs."""
    name = "train" if rule.startswith(TRAIN_PREFIX) else rule
    if name not in STAGES:
        raise KeyError(f"rule {rule}: no stage (transdyn.stages.STAGES names {sorted(STAGES)})")
    module, function = STAGES[name].split(":")
    return getattr(importlib.import_module(module), function)


def _named(fields) -> dict:
    """{name: value} of a Snakemake Namedlist's named entries."""
    return dict(fields.items())


def job_threads(job) -> int:
    """The CPU threads a job may use: Slurm's cpus_per_task where the profile
    sets it, else the rule's threads."""
    return int(job.resources.get("cpus_per_task", 0) or job.threads)


def job_arguments(rule: str, function, job) -> dict:
    """The keyword arguments of function from a Snakemake job: its named
    wildcards (block, p and h as ints), inputs, outputs and params, and four
    derived ones: ``key`` (the grid.ModelKey of the model directory the job
    names ``model``, its input or output), ``test_splits`` ({test role:
    path} of the inputs named test_*), ``inputs`` (every named input) and
    ``threads`` (Slurm's cpus_per_task where the profile sets it, else the
    rule's threads). A required parameter the job does not name is an error."""
    offered = {}
    wildcards = typed_wildcards(_named(job.wildcards))
    for fields in (wildcards, _named(job.input), _named(job.output), _named(job.params)):
        for name, value in fields.items():
            if name in offered:
                raise ValueError(f"rule {rule}: {name!r} is named twice (wildcard, input, output or param)")
            offered[name] = value
    inputs = _named(job.input)
    offered.update(inputs=inputs,
                   test_splits={role: path for role, path in inputs.items() if role.startswith("test_")},
                   threads=job_threads(job))
    parameters = inspect.signature(function).parameters
    if "key" in parameters and "model" in offered:
        offered["key"] = model_dir_key(offered["model"])
    where = f"rule {rule}: {function.__module__}.{function.__name__}"
    missing = [name for name, p in parameters.items() if p.default is p.empty and name not in offered]
    if missing:
        raise TypeError(f"{where} needs {missing}, which the rule does not name")
    unused = _unused(job, parameters)
    if unused:
        raise TypeError(f"{where} does not take {unused}, which the rule declares")
    return {name: offered[name] for name in parameters if name in offered}


def _unused(job, parameters) -> list[str]:
    """The inputs, outputs and params a job names that its function does not
    take: an input counts as taken through ``inputs`` (every named input) or,
    for a test split, ``test_splits``. Wildcards need not be taken: they
    name the files, which the function gets."""
    declared = [*_named(job.input), *_named(job.output), *_named(job.params)]
    taken = set(parameters)
    if "inputs" in taken:
        taken |= set(_named(job.input))
    if "test_splits" in taken:
        taken |= {name for name in _named(job.input) if name.startswith("test_")}
    return sorted(set(declared) - taken)


def run_job(job) -> None:
    """The stage of job's rule, with its log file (workflow/scripts/stage.py)."""
    limit_threads(job_threads(job))   # before the stage's module imports numpy, torch or TensorFlow
    function = stage_of(job.rule)
    arguments = job_arguments(job.rule, function, job)
    run_logged(lambda: function(**arguments), job.log[0] if job.log else None)
