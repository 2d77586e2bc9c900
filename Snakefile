# transdyn: the benchmark of PAPER.md as one workflow. Thin by design: the
# logic lives in src/transdyn; rules only call it. See README.md.
from snakemake.utils import min_version, validate

min_version("9.0")


configfile: "workflow/config/config.yaml"


validate(config, "workflow/schemas/config.schema.yaml")


report: "workflow/report/workflow.rst"


include: "workflow/rules/common.smk"
include: "workflow/rules/data.smk"


rule all:
    default_target: True
    input:
        data_targets(),


rule data:
    input:
        data_targets(),
