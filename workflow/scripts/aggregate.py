"""rule aggregate: Figures 4 and 5, tables, report.html and the report's MLflow run."""
from transdyn.logs import run_logged
from transdyn import stages

run_logged(
    lambda: stages.aggregate(
        snakemake.input.errors, snakemake.input.runs, snakemake.params.outputs, snakemake.params.config,
        snakemake.input.manifest, captions=snakemake.params.captions, shift_paths=snakemake.input.shift,
        check_path=(list(snakemake.input.check) or [None])[0],
    ),
    snakemake.log[0],
)
