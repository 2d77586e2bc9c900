"""rule split: training / validation / test_iid / test_transfer_{1,2,3}."""
from pathlib import Path

from transdyn.logs import run_logged
from transdyn.splits import write_splits

run_logged(
    lambda: write_splits(
        snakemake.input[0], Path(snakemake.output[0]).parent, snakemake.wildcards.dataset, snakemake.params.layout
    ),
    snakemake.log[0],
)
