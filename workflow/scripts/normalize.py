"""rule normalize: standardization statistics of every (p, h, averaging)."""
from transdyn.logs import run_logged
from transdyn import stages

run_logged(
    lambda: stages.normalize(snakemake.input[0], snakemake.output, snakemake.params.settings),
    snakemake.log[0],
)
