"""Every rule's script: the function its rule names in transdyn.stages.STAGES,
called with the job's named inputs, outputs, params and wildcards."""
from transdyn.stages import run_job

run_job(snakemake)
