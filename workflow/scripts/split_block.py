"""rule split_block: training_b{k} / validation_b{k}, a rotation block's training data."""
from pathlib import Path

from transdyn.logs import run_logged
from transdyn import stages

w, p = snakemake.wildcards, snakemake.params
run_logged(
    lambda: stages.split_block(snakemake.input[0], Path(snakemake.output.training).parent, w.dataset,
                               p.data, p.layout, int(w.block)),
    snakemake.log[0],
)
