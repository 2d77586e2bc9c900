"""rule manifest: hashes and origins of every data file (results/<label>/manifest.json)."""
from transdyn.logs import run_logged
from transdyn.provenance import write_manifest

run_logged(
    lambda: write_manifest(list(snakemake.input), snakemake.output[0], snakemake.params.config),
    snakemake.log[0],
)
