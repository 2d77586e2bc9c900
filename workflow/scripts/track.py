"""rule track: create the MLflow store once and log every model's run."""
from transdyn.logs import run_logged
from transdyn.reporting import track_models

run_logged(
    lambda: track_models(snakemake.input.records, snakemake.output[0], snakemake.params.tracking,
                         snakemake.params.label, snakemake.params.datasets,
                         snakemake.input.manifest),
    snakemake.log[0],
)
