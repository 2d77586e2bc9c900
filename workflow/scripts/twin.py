"""rule twin: the CAD twin of a real recording."""
from transdyn.logs import run_logged
from transdyn.pipeline import write_twin

run_logged(
    lambda: write_twin(snakemake.input[0], snakemake.output.npz, snakemake.params.twin, snakemake.params.dt),
    snakemake.log[0],
)
