# Conda environment for users who run `snakemake --software-deployment-method conda`.
# The tested path is the pip venv built by `make venv` from requirements.lock
# (conda channels are not reachable on the build machine, so this file is untested there).
name: transdyn
channels:
  - conda-forge
dependencies:
  - python=3.11
  - pip
  - pip:
      - -r requirements.lock
