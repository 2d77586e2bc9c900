"""rule normalize: standardization statistics of every (p, h, averaging)."""
from transdyn.logs import run_logged
from transdyn.pipeline import write_normalization

run_logged(
    lambda: write_normalization(snakemake.input[0], snakemake.output, snakemake.params.settings),
    snakemake.log[0],
)
