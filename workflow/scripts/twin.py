"""rule twin: the sim variant, our CAD twin of the real recording or the release's own."""
from transdyn.logs import run_logged
from transdyn.pipeline import write_sim_recording

p = snakemake.params
run_logged(
    lambda: write_sim_recording(snakemake.input[0], snakemake.output.npz, snakemake.wildcards.dataset,
                                p.data, p.twin, p.dt, p.layout),
    snakemake.log[0],
)
