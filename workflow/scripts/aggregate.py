"""rule aggregate: Figures 4 and 5, tables, report.html and the report's MLflow run."""
from transdyn.logs import run_logged
from transdyn.reporting import aggregate_all

run_logged(
    lambda: aggregate_all(
        snakemake.input.errors, snakemake.input.runs, snakemake.params.outputs, snakemake.params.config,
        snakemake.input.manifest,
    ),
    snakemake.log[0],
)
