"""rule normalize: standardization statistics of one (p, h, averaging)."""
from transdyn.logs import run_logged
from transdyn.pipeline import write_normalization

w = snakemake.wildcards
run_logged(
    lambda: write_normalization(snakemake.input[0], snakemake.output[0], int(w.p), int(w.h), w.avg == "avg"),
    snakemake.log[0],
)
