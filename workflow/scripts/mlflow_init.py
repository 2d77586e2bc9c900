"""rule mlflow_init: create and migrate the MLflow store and experiments once."""
from transdyn.logs import run_logged
from transdyn.reporting import init_tracking

run_logged(
    lambda: init_tracking(snakemake.params.tracking, snakemake.params.datasets, snakemake.output[0]),
    snakemake.log[0],
)
