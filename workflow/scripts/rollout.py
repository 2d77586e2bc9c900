"""rule rollout: a one-step model's recursive rollouts to every recursive horizon, scored per test split."""
from transdyn.logs import run_logged
from transdyn import stages

w, inp, p = snakemake.wildcards, snakemake.input, snakemake.params
cell = dict(variant=w.variant, dataset=w.dataset, block=int(w.block), method=w.method, h=int(w.h), avg=w.avg)
splits = {name: path for name, path in inp.items() if name.startswith("test_")}
data = {role: inp[role] for role in ("training", "validation", "normalization", *splits)}
outputs = {int(h): (e, r) for h, e, r in zip(p.horizons, snakemake.output.errors, snakemake.output.records)}
run_logged(
    lambda: stages.rollout(inp.model, splits, outputs, cell, p.context, data, test_blocks=p.test_blocks),
    snakemake.log[0],
)
