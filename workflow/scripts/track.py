"""rule track: create the MLflow store once and log every model's run."""
from transdyn.logs import run_logged
from transdyn import stages

run_logged(
    lambda: stages.track(snakemake.input.records, snakemake.output[0], snakemake.params.tracking,
                         snakemake.params.label, snakemake.params.datasets,
                         snakemake.input.manifest),
    snakemake.log[0],
)
