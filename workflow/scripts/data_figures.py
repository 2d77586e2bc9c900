"""rule data_figures: Figure 2 and the twin-vs-recording overlay."""
from transdyn.logs import run_logged
from transdyn import stages

p = snakemake.params
run_logged(
    lambda: stages.data_figures(
        snakemake.input.real, snakemake.input.sim, snakemake.output.figure2, snakemake.output.overlay,
        p.layout, p.distributions, p.rollout, p.source,
    ),
    snakemake.log[0],
)
