"""transdyn: does a learned dynamics model stay accurate when the controller changes?

A reproduction of "A Real-Robot Dataset for Assessing Transferability of Learned
Dynamics Models" (ICRA 2020) as a library plus a Snakemake workflow.
"""

__version__ = "0.1.0"
