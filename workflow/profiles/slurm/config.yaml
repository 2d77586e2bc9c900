# Slurm profile: every job of the workflow becomes one Slurm job through
# snakemake-executor-plugin-slurm (pinned in envs/requirements.lock).
#
#   make venv                                       # the plugin is in the lock
#   export MLFLOW_TRACKING_URI=http://<host>:5000   # an `mlflow server` (see below)
#   snakemake --workflow-profile workflow/profiles/slurm --configfile workflow/config/paper.yaml
#
# Run snakemake on the login node; it submits with sbatch and polls with squeue.
# The working directory, the venv and results/ must be on a file system that
# every node mounts at the same path (Snakemake's default shared-fs mode).
#
# Cluster-specific choices are read from environment variables, so this file
# runs unchanged on a CPU-only cluster (and on the single-node test cluster of
# .ci/slurm-setup.sh, used by tests/test_slurm.py):
#   TRANSDYN_SLURM_PARTITION      partition of every job (default: the cluster's default partition)
#   TRANSDYN_SLURM_GPUS           GPUs per job of train_nn, train_nn_ensemble, train_eql, train_svgp
#                                 (default 0: no GPU requested, they train on CPU)
#   TRANSDYN_SLURM_GPU_PARTITION  partition of those GPU jobs (default: TRANSDYN_SLURM_PARTITION)
#   TRANSDYN_SLURM_GPU_MODEL      optional GPU model (sbatch --gpus=<model>:<n>)
#   TRANSDYN_SLURM_ACCOUNT        account of every job (default: none given; the
#                                 plugin then guesses one, or submits without)
# e.g. for the paper's budgets on a GPU cluster:
#   TRANSDYN_SLURM_GPUS=1 TRANSDYN_SLURM_GPU_PARTITION=gpu snakemake --workflow-profile ...
# The GPU request is opt-in because sbatch refuses a job asking for a GPU that
# no node has ("Invalid generic resource (gres) specification", or "Requested
# node configuration is not available"), and the workflow stops there: with
# the default, the same profile also schedules on CPU-only nodes. The three
# methods pick the GPU up themselves (hyperparameters.device: auto).
#
# Tracking: on several nodes the default sqlite store under results/mlflow
# is unsafe (its lock is an fcntl lock, unreliable across NFS clients): use an
# `mlflow server`. Only the track and aggregate jobs talk to it. Never run an
# unauthenticated server on 0.0.0.0 (whoever reaches the port can read, change
# and delete every run). Either
#   - your own server, bound to 127.0.0.1 on the login node:
#       mlflow server --host 127.0.0.1 --port 5000 --workers 1 \
#           --backend-store-uri sqlite:///$PWD/results/mlflow/server.db \
#           --artifacts-destination $PWD/results/mlflow/server-artifacts
#     track and aggregate are localrules: they run beside snakemake on the
#     login node, so they reach it there (from a laptop, a tunnel shows the UI:
#       ssh -fN -o ExitOnForwardFailure=yes -L 5000:127.0.0.1:5000 <login node>
#     then http://127.0.0.1:5000); every
#     user of a shared login node still reaches 127.0.0.1, so there too use
#   - a shared server with MLflow's basic-auth app (needs Flask-WTF, mlflow[auth]):
#       MLFLOW_AUTH_CONFIG_PATH=<auth.ini with admin_password, mode 600> \
#       MLFLOW_FLASK_SERVER_SECRET_KEY=<random> \
#       mlflow server --app-name basic-auth --host <internal ip> --port 5000 ... \
#           --allowed-hosts "<host>,<host>:5000"
#     (MLflow 3.18 answers 403 to a Host header other than localhost or a
#     private IP unless --allowed-hosts names it), with the credentials in
#     MLFLOW_TRACKING_USERNAME / MLFLOW_TRACKING_PASSWORD or ~/.mlflow/credentials
#     (mode 600), never in the URI.
# Then export MLFLOW_TRACKING_URI=http://127.0.0.1:5000 (or http://<host>:5000)
# before snakemake: sbatch is called with --export=ALL, so the variable reaches
# every job (the plugin's job steps drop SLURM_* variables only). Where a site
# strips the environment, pass the URI as config instead, which travels on each
# job's command line (visible in ps and Slurm's records: no credentials there):
#   --config 'tracking={uri: "http://<host>:5000", ui: "http://<host>:5000"}'
# A store that is down or refuses the login never fails the run: track and
# aggregate give up within tracking.max_wait_s, the report says tracking failed,
# and `snakemake ... --forcerun track` logs every record once it is back.
#
# Resources are sized for the default and paper budgets (bench/bench_training.py: default
# peaks below 8 GB; the data are the release's size in both). mem_mb doubles on
# the retry of a job that failed (e.g. killed for memory). Tune them here, or
# per run: --set-resources train_nn:runtime=2880 -- but a command-line
# --set-resources (or --default-resources) replaces this file's whole table,
# so repeat every entry you keep.
# cpus_per_task is at most 2 so that every job fits a 2-core node; torch and
# TensorFlow use the CPUs Slurm gives the job.
__use_yte__: true

__definitions__:
  - import os
  - partition = os.environ.get("TRANSDYN_SLURM_PARTITION", "")
  - gpus = int(os.environ.get("TRANSDYN_SLURM_GPUS") or 0)
  - gpu_partition = os.environ.get("TRANSDYN_SLURM_GPU_PARTITION", "") or partition
  - gpu_model = os.environ.get("TRANSDYN_SLURM_GPU_MODEL", "")
  - account = os.environ.get("TRANSDYN_SLURM_ACCOUNT", "")

executor: slurm
jobs: 50                       # at most this many jobs queued or running at once
retries: 1
rerun-incomplete: true
latency-wait: 60               # seconds to wait for outputs to appear on a shared file system

# The plugin's default status check is sacct, which needs slurmdbd accounting;
# squeue works on every cluster as long as MinJobAge (seconds finished jobs stay
# in squeue; Slurm's default 300) is >= 3 x the first check interval below,
# else the plugin silently falls back to sacct.
slurm-status-command: squeue
slurm-init-seconds-before-status-checks: 10
slurm-jobname-prefix: transdyn
slurm-keep-successful-logs: true   # .snakemake/slurm_logs/rule_<rule>/<wildcards>/<jobid>.log

default-resources:
  mem_mb: "2000 * attempt"
  runtime: 60                  # minutes
  cpus_per_task: 1
  ?if partition:
    slurm_partition: ?repr(partition)
  ?if account:
    slurm_account: ?repr(account)

set-resources:
  # data stages: the emulator records 2 x 200 rollouts x 15000 steps
  acquire:
    mem_mb: "4000 * attempt"
    runtime: 120
  twin:
    mem_mb: "4000 * attempt"
    runtime: 120
  split:
    mem_mb: "2000 * attempt"
    runtime: 30
  split_block:                 # a rotation block's training and validation splits
    mem_mb: "2000 * attempt"
    runtime: 30
  normalize:
    mem_mb: "4000 * attempt"
    runtime: 60
  data_figures:
    mem_mb: "2000 * attempt"
    runtime: 30
  # training, one job per (method, variant, dataset, horizon, history, averaging)
  train_linear:
    mem_mb: "8000 * attempt"
    runtime: 120
  train_linear_sgd:
    mem_mb: "4000 * attempt"
    runtime: 240
  train_nn:                    # paper: 108-point grid x 40 epochs
    mem_mb: "8000 * attempt"
    runtime: 1440
    cpus_per_task: 2
    gpu: ?gpus
    ?if gpus and gpu_partition:
      slurm_partition: ?repr(gpu_partition)
    ?if gpus and gpu_model:
      gpu_model: ?repr(gpu_model)
  train_nn_ensemble:           # 5 nn members, each the nn fit with another seed
    mem_mb: "8000 * attempt"
    runtime: 2880
    cpus_per_task: 2
    gpu: ?gpus
    ?if gpus and gpu_partition:
      slurm_partition: ?repr(gpu_partition)
    ?if gpus and gpu_model:
      gpu_model: ?repr(gpu_model)
  train_eql:                   # paper: 240-point grid x 40 epochs
    mem_mb: "8000 * attempt"
    runtime: 1440
    cpus_per_task: 2
    gpu: ?gpus
    ?if gpus and gpu_partition:
      slurm_partition: ?repr(gpu_partition)
    ?if gpus and gpu_model:
      gpu_model: ?repr(gpu_model)
  train_svgp:                  # paper: 1000 inducing points, 20000 steps
    mem_mb: "8000 * attempt"
    runtime: 720
    cpus_per_task: 2
    gpu: ?gpus
    ?if gpus and gpu_partition:
      slurm_partition: ?repr(gpu_partition)
    ?if gpus and gpu_model:
      gpu_model: ?repr(gpu_model)
  train_sysid_cad:
    mem_mb: "4000 * attempt"
    runtime: 60
  train_sysid_ls:
    mem_mb: "8000 * attempt"
    runtime: 120
  train_sysid_lmi:
    mem_mb: "8000 * attempt"
    runtime: 120
  # scoring every start index of every test split (paper: stride 1)
  evaluate:
    mem_mb: "8000 * attempt"
    runtime: 240
  # a one-step model fed its predictions P steps ahead at every start index:
  # P batched predictions per test split (paper: P up to 1000, stride 1)
  rollout:
    mem_mb: "8000 * attempt"
    runtime: 1440
  shift:                       # MMD^2 with permutations per (cell, test split)
    mem_mb: "4000 * attempt"
    runtime: 120
