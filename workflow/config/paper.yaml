# The paper's budgets (the paper, Sec. V; docs/protocol.md, "Budgets"), meant for a GPU or a cluster.
# Overlays config.yaml: data stages and layout are the release's already.
budget: paper

methods:
  nn:
    hyperparameters:
      grid:
        lr: [0.01, 0.001, 0.0001]
        l2: [0.0, 0.01, 0.0001]
        layers: [2, 3, 4]
        units: [64, 128, 256, 512]
      batch_size: 512
      max_epochs: 40        # the published code's settings files; the paper states none
      patience: 40          # reference: no early stopping (the best epoch is still kept)
      max_batches_per_epoch: null
      max_validation_windows: null
      lr_cuts: 0              # a constant lr, as the reference (the default budget cuts it on plateaus)
      weight_average: null    # the weights themselves, as the reference
      cache_mb: 1024          # full epochs: every window gathered once pays (below 1 GB)
      device: auto
  nn-ensemble:
    # the paper's nn epochs per member (nn's entry above, taken over); the
    # grid is not searched again per member (5 x 108 fits): nn's default point
    hyperparameters:
      n_members: 5
      grid: {lr: [0.003], l2: [0.0001], layers: [2], units: [128]}
  eql:
    hyperparameters:
      grid:
        lr: [0.01, 0.001, 0.0001]
        layers: [2, 3]
        unit_groups: [10, 20]
        l0_lambda: [0.0001, 0.0001438, 0.0002069, 0.0002976, 0.0004281, 0.0006158, 0.0008859,
                    0.001274, 0.001833, 0.002637, 0.003793, 0.005456, 0.007848, 0.01129,
                    0.01624, 0.02336, 0.0336, 0.04833, 0.06952, 0.1]   # np.logspace(-4, -1, 20)
      epochs_phase1: 20
      epochs_phase2: 20
      patience: 20          # fixed-length phases at a constant lr, as the reference
      lr_cuts: 0
      weight_average: null
      division_threshold: 0.1
      batch_size: 512
      adam_beta1: 0.4       # the published code's settings file
      max_batches_per_epoch: null
      max_validation_windows: null
      cache_mb: 1024
      device: auto
  svgp:
    hyperparameters:
      optimizer: stochastic  # the paper's Adam on the minibatch ELBO
      n_inducing: 1000
      batch_size: 1000
      n_steps: 20000        # about 40 epochs of ~494k windows; the paper states none
      learning_rate: 0.01
      eval_every: 500
      patience: 10
      lr_cuts: 0            # a constant step size, as the paper's Adam
      n_eval: 4096
      lengthscale: 1.0
      noise_variance: 0.1
      predict_batch: 1024
      natgrad_gamma: null   # Adam on everything and random Z, as the paper's GPflow SVGP
      init: random
  linear:
    hyperparameters: {ridge: 0.0, jitter: 1.0e-12, batch_size: 8192, max_windows: null,
                      gram_budget_gflop: null}   # every window
  linear-sgd:
    hyperparameters: {lr: 0.001, batch_size: 512, max_epochs: 40, patience: 5, lr_cuts: 0, weight_average: null,
                      max_batches_per_epoch: null, validation_windows: null}

evaluation:
  stride: 1          # every shared start index, as the paper
  # not 1000: an svgp rollout to 100 took 60-190 s at the default budget
  # (stride 10, 50 inducing points); stride 1 and 1000 inducing points make
  # that ~200x, and 1000 steps 10x more again: days per model
  recursive: {horizons: [10, 100]}

benchmark:
  # the full rotation: train on each of the four controller distributions in
  # turn (the paper trains on block 0 only; its tables and findings stay block 0's)
  train_blocks: [0, 1, 2, 3]
