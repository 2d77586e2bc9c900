"""Every rule's script: the function its rule names in transdyn.stages.STAGES,
called with the job's named inputs, outputs, params and wildcards."""
import sys
from pathlib import Path

try:
    from transdyn.stages import run_job
except ModuleNotFoundError as error:
    if error.name != "transdyn":
        raise
    # an environment with the dependencies only (Snakemake's conda env,
    # envs/transdyn.yaml): the checkout's own package
    sys.path.insert(0, str(Path(snakemake.scriptdir).resolve().parents[1] / "src"))
    from transdyn.stages import run_job

run_job(snakemake)
