"""rule split: training / validation / test_iid / test_transfer_{1,2,3}, cut or as released."""
from pathlib import Path

from transdyn.logs import run_logged
from transdyn import stages

w, p = snakemake.wildcards, snakemake.params
run_logged(
    lambda: stages.split(snakemake.input[0], Path(snakemake.output[0]).parent, w.dataset, w.variant,
                              p.data, p.layout),
    snakemake.log[0],
)
