"""rule acquire: the real recording from the emulator, Edmond or a local dir."""
from pathlib import Path

from transdyn import stages
from transdyn.logs import run_logged

run_logged(
    lambda: stages.acquire(snakemake.params.config, snakemake.wildcards.dataset, Path(snakemake.output.npz)),
    snakemake.log[0],
)
