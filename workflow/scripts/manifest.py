"""rule manifest: hashes and origins of every data file (results/<label>/manifest.json)."""
from transdyn.logs import run_logged
from transdyn import stages

run_logged(
    lambda: stages.manifest(snakemake.input, snakemake.output[0], snakemake.params.config),
    snakemake.log[0],
)
