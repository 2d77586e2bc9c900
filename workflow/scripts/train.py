"""rule train_<method>: fit one method on one (variant, dataset, p, h, averaging) cell."""
from transdyn.logs import run_logged
from transdyn import stages

w, p = snakemake.wildcards, snakemake.params
# the CPUs of this job: Slurm's cpus_per_task where the profile sets it, else the rule's threads
threads = int(snakemake.resources.get("cpus_per_task", 0) or snakemake.threads)
run_logged(
    lambda: stages.train(
        p.method, p.hyperparameters, p.training, snakemake.input.training, snakemake.input.validation,
        snakemake.input.normalization, snakemake.output[0], int(w.p), int(w.h), w.avg, threads,
    ),
    snakemake.log[0],
)
