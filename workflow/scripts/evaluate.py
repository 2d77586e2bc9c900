"""rule evaluate: errors of one model per test split, and the record of its MLflow run."""
from transdyn.logs import run_logged
from transdyn import stages

w, inp = snakemake.wildcards, snakemake.input
cell = dict(variant=w.variant, dataset=w.dataset, block=int(w.block), method=w.method, p=int(w.p), h=int(w.h),
            avg=w.avg)
splits = {name: path for name, path in inp.items() if name.startswith("test_")}
data = {role: inp[role] for role in ("training", "validation", "normalization", *splits)}
run_logged(
    lambda: stages.evaluate(
        inp.model, splits, snakemake.output.errors, snakemake.output.record, cell, snakemake.params.context,
        data, train_benchmark=snakemake.params.train_benchmark, test_blocks=snakemake.params.test_blocks,
    ),
    snakemake.log[0],
)
