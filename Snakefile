# transdyn: the benchmark of "A Real-Robot Dataset for Assessing Transferability of
# Learned Dynamics Models" (ICRA 2020) as one workflow. Thin by design: the
# logic lives in src/transdyn; rules only call it. See README.md.
import os

from snakemake.utils import min_version, validate

min_version("9.0")


# Paths from the Snakefile, so `--directory elsewhere` (the tests) works too.
configfile: os.path.join(workflow.basedir, "workflow/config/config.yaml")


validate(config, os.path.join(workflow.basedir, "workflow/schemas/config.schema.yaml"))


report: "workflow/report/workflow.rst"


include: "workflow/rules/common.smk"
include: "workflow/rules/data.smk"
include: "workflow/rules/train.smk"
include: "workflow/rules/evaluate.smk"


# The jobs that only gather and talk to the MLflow store run beside snakemake
# itself, never on a cluster node: one place reaches the store, and it is the
# one the user started the run from.
localrules:
    all,
    data,
    models,
    manifest,
    track,
    aggregate,


rule all:
    default_target: True
    input:
        data_targets(),
        report_targets(),


rule data:
    input:
        data_targets(),


rule models:
    input:
        model_dirs(),
