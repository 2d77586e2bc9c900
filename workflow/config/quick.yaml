# Quick look: the whole default grid in about 10 minutes on 2 cores, with
# learners capped far below convergence. Overlays config.yaml
# (snakemake -j2 --configfile workflow/config/quick.yaml). Results go to
# results/quick/, beside the default run's, never mixed with them; the
# report opens with a line saying that its learners are not converged and
# that its rankings and findings are previews.
budget: quick

data:
  name: quick

methods:
  linear-sgd:
    hyperparameters: {max_epochs: 10, patience: 3}
  nn:
    hyperparameters: {max_epochs: 10, max_batches_per_epoch: 100, patience: 3, weight_average: null}
  nn-ensemble:
    hyperparameters: {n_members: 3}   # and nn's above
  svgp:
    hyperparameters: {n_inducing: 50, n_steps: 150, eval_every: 50, patience: 3, n_subsample: 1024,
                      max_iterations: 100}
  eql:
    hyperparameters: {epochs_phase1: 10, epochs_phase2: 10, patience: 3, weight_average: null}

evaluation:
  stride: 20
  recursive: {horizons: [10]}

report:
  n_bootstrap: 200
