"""rule shift: covariate shift between a training block's windows and each test split's, per cell."""
from transdyn.logs import run_logged
from transdyn import stages

w, p = snakemake.wildcards, snakemake.params
run_logged(
    lambda: stages.shift(
        snakemake.input.training,
        dict(zip(p.roles, snakemake.input.tests)),
        snakemake.input.normalization,
        p.settings,
        snakemake.output[0],
        p.shift,
        p.stride,
        p.seed,
        w.variant,
        w.dataset,
        block=int(w.block),
        test_blocks=p.test_blocks,
    ),
    snakemake.log[0],
)
