"""rule twin: the sim variant, our CAD twin of the real recording or the release's own."""
from transdyn.logs import run_logged
from transdyn import stages

p = snakemake.params
run_logged(
    lambda: stages.twin(snakemake.input[0], snakemake.output.npz, snakemake.wildcards.dataset,
                                p.data, p.twin, p.dt, p.layout),
    snakemake.log[0],
)
