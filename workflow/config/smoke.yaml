# Smoke budget: the whole DAG on tiny data (tests and CI). Overlays config.yaml.
# Trimmed: 2 test / 1 validation / 3 training rollouts per block (release: 9/3/38)
# and 2600 recorded steps per rollout (release: 15000), so T = 1600 after the prefix.
budget: smoke

layout:
  n_test: 2
  n_validation: 1
  n_training: 3
  n_steps_recorded: 2600
  n_prefix: 1000

# Every method, on a narrowed grid: horizons {1, 10} and history 1
# (default: horizons {1, 10, 100, 1000}, histories {1, 10}), and a rotation
# over training blocks 0 and 3 (default: block 0 only).
benchmark:
  horizons: [1, 10]
  histories: [1]
  train_blocks: [0, 3]     # a rotation of two blocks: the paper's left/low and full/high

# The learners keep the default's plateau rule with caps that suit tiny data
# (an epoch here is one pass over ~4800 windows, 10 batches).
methods:
  linear-sgd:
    hyperparameters: {max_epochs: 40}
  nn:
    hyperparameters: {max_epochs: 40}
  nn-ensemble:
    histories: [1]           # the smoke grid's only history
    hyperparameters: {n_members: 3}   # and nn's, max_epochs 40 included
  eql:
    hyperparameters: {epochs_phase1: 20, epochs_phase2: 20}
  svgp:
    # real data only: the sim variant runs the same code, and each svgp job
    # spends ~10 s of CPU importing TensorFlow (the smoke DAG's costliest jobs)
    variants: [real]
    hyperparameters: {n_inducing: 32, batch_size: 256, n_steps: 150, n_subsample: 512, max_iterations: 60}

evaluation:
  stride: 2
  shift: {n_samples: 100, n_permutations: 50}
  recursive: {horizons: [10]}

report:
  n_bootstrap: 100
