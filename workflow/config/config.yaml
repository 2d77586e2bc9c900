# Default budget: the full protocol with reduced training budgets (docs/protocol.md, "Budgets").
# smoke.yaml and paper.yaml overlay this file (snakemake --configfile ...).
budget: default
# reference: docs/reference/emulator-default.npz   # rank against a finished run's
# models instead of training them again (docs/extending.md, "Rank your method
# against the reference"); unset here: every method is trained

data:
  # emulator (offline default: the lab emulator records both datasets) |
  # edmond (download the real release) | local (a directory in the release format)
  source: emulator
  # Results go to results/<name>/; null: the source's name. Two sources (or
  # two local directories with their own names) never share a results tree.
  name: null
  datasets: [Sines, GPs]
  local_dir: null
  # Largest recording accepted, in bytes of array data (from the npz members'
  # headers, before anything is read): the release's largest file holds
  # 360 MB, so 4 GB refuses a zip bomb or a mislabelled file without
  # allocating it.
  max_bytes: 4000000000
  # derive: cut the _full recordings into the splits (the release's own rule) |
  # release: use the published per-split files (edmond / local only)
  splits: derive
  # simulate: the CAD twin of the real recording | release: the published
  # Sim_Sines_* files (the release has a twin of Sines only; GPs is simulated)
  twin: simulate
  edmond:
    doi: "10.17617/3.ZT6K7P"
    # A Dataverse installation: the dataset's file list comes from
    # <base_url>/api/datasets/:persistentId/?persistentId=doi:<doi>, each file
    # from <base_url>/api/access/datafile/<id>, checked against its listed MD5.
    base_url: "https://edmond.mpg.de"
    # Pinned sha256 per release file name, e.g. Sines_full.npz: <64 hex digits>.
    # None is pinned yet: the release publishes none and nobody here could
    # reach Edmond; workflow/config/real.yaml has the place for them.
    sha256: {}
    # outside results/ (Snakemake's resources/ convention), so that `make clean` keeps it
    cache_dir: resources/cache/edmond
    timeout_s: 60        # seconds to connect or to wait for the next bytes
    retries: 3           # further tries after a 5xx answer or a dropped connection
    allow_http: false    # refuse a plain-http base_url unless set (the tests' local server)

# Layout of a _full recording: n_blocks blocks of block_size rollouts,
# one block per controller distribution; block 0 is the training distribution.
layout:
  n_blocks: 4
  n_test: 9
  n_validation: 3
  n_training: 38
  n_steps_recorded: 15000   # emulator records this many steps per rollout
  n_prefix: 1000            # discarded when splitting, so T = 14000

emulator:
  seed: 20200601
  dt: 0.001
  initial_position: [0.0, 0.9, -1.7]         # rad, every rollout starts here
  # The driver's constants (facts of the hardware, not effects):
  max_current: 2.0                           # A, the driver's software cap
  motor_torque_constant: 0.02                # Nm/A, the value the driver assumes
  gear_ratio: 9.0                            # two 3:1 timing-belt stages
  # hardware: a motor board drives two motors and the driver numbers them
  # in order (joint i on board i // 2), so joints 0 and 1 share board 0 and
  # the tip joint has board 1 to itself; one CAN frame per board and tick
  boards: [0, 0, 1]
  # How the emulated robot differs from its CAD model: one entry per effect,
  # each switched off by `false` (docs/robot-and-emulator.md, "Emulator
  # effects", has the formulas). Each comment says where the number comes from.
  effects:
    # estimate: the URDF's inertias come from CAD of the printed links without
    # cables, screws and belts; such models are commonly 10-30 % off
    link_parameters: {scale_std: 0.2}
    # estimate: a ~25 g rotor ring at ~22 mm radius is ~1.3e-5 kg m^2 at the
    # motor (T-Motor Antigravity 4004, 45 mm rotor), times 9^2 at the joint
    rotor_inertia: {inertia: [1.0e-3, 1.0e-3, 1.0e-3]}          # kg m^2
    # estimate: no measured value is published
    viscous_friction: {coefficient: [0.0016, 0.0016, 0.0016]}  # Nms/rad
    # estimate: none published; a few % of the 0.36 Nm torque limit.
    # velocity_scale smooths sign(v) so that fixed-step integration does not chatter
    coulomb_friction: {torque: [0.006, 0.006, 0.004], velocity_scale: 0.01}   # Nm, rad/s
    # estimate: breakaway friction of belt drives and ball bearings is commonly
    # 1.2-2x the Coulomb level, falling off within a few 0.01 rad/s (Stribeck)
    stiction: {breakaway_ratio: 1.5, stribeck_velocity: 0.05}  # -, rad/s
    # estimate: the belt tensioner and pulley run-out make the belt tension,
    # hence the friction, vary with the angle; once per revolution of the
    # intermediate 3:1 shaft, i.e. 3 times per joint revolution, by +-20 %
    position_friction: {modulation: 0.2, periods_per_joint_revolution: 3}
    # estimate: LuGre bristles (Canudas de Wit et al. 1995), so that a joint
    # sticks below breakaway and pre-slides (hysteretically) before it slides.
    # stiffness: the Coulomb level reached over ~1e-4 rad at the joint (3
    # encoder counts), i.e. coulomb torque / 1e-4; damping: half-critical for
    # the bristle mode on the 1e-3 kg m^2 rotor, sqrt(stiffness * inertia);
    # damping_velocity: the damping fades with speed as exp(-(v / v_d)^2)
    # (Canudas de Wit et al. 1995), v_d at the Stribeck velocity, so that it
    # keeps LuGre passive (sigma_1 |v| exp(-(v / v_d)^2) <= 4 x the friction
    # level at every speed: the plant checks it)
    presliding: {stiffness: [60.0, 60.0, 40.0], damping: [0.25, 0.25, 0.2], damping_velocity: 0.05}   # Nm/rad, Nms/rad, rad/s
    # hardware: field-oriented current control at 10 kHz with about 400 Hz
    # bandwidth, i.e. a first-order lag of about 0.4 ms
    current_loop: {time_constant: 0.0004}                      # s
    # data sheet: the actuator module gives 2.5 Nm at 12 A at the joint, i.e.
    # 0.0231 Nm/A at the motor, against the driver's 0.02 Nm/A (2.5 / 12 / 9 / 0.02)
    torque_constant: {ratio: 1.157}
    # estimate: at the 2 A software cap the motor is far from magnetic
    # saturation; a few % at most
    torque_constant_droop: {fraction: 0.03}                    # lost at max_current
    # period: the motor's 18 slots and 24 magnets cog lcm(18, 24) = 72 times per
    # revolution; amplitude: estimate, ~0.45 mNm at the motor, i.e. 0.004 Nm at
    # the joint (x 9); harmonics: estimate, the 2nd and 3rd harmonics of the
    # 72 per revolution at 30 % and 10 % of it, with a random phase per joint
    cogging: {torque: 0.004, periods_per_motor_revolution: 72, harmonics: [1.0, 0.3, 0.1]}  # Nm at the joint
    # estimate: AT3 steel-cord belts (EA ~1e5 N), two pre-tensioned spans of
    # ~0.1 m on a ~15 mm output pulley give ~450 Nm/rad at the joint, the first
    # stage and the polyurethane teeth in series bring it to ~300; the tip
    # joint's last belt runs the length of the upper link (~0.16 m against
    # ~0.1 m), and a span's stiffness goes as 1 / length: ~200. Polyurethane's
    # loss factor ~0.1 gives a damping ratio ~0.05. The encoder is on the motor
    # side, so the reported angle is the motor's. substeps: integration steps per
    # tick (checked against the belt's fastest mode)
    belt_compliance: {stiffness: [300.0, 300.0, 200.0], damping_ratio: 0.05, substeps: 3}   # Nm/rad
    # estimate: elastic stops 0.1 rad beyond the driver's soft limits (the soft
    # limits themselves lie just outside the URDF's joint limits), a
    # printed-plastic stop of ~20 Nm/rad: 0.36 Nm pushes it 18 mrad in
    hard_stops: {margin: [0.1, 0.1, 0.1], stiffness: 20.0, damping: 0.05}   # rad, Nm/rad, Nms/rad
    # estimate: as the finger's driver does it (robot_fingers / blmc_robots,
    # apply_action), the torque computed from the observation of tick t (the
    # safety layer applied) is sent at once, and acts until the next one: a
    # CAN frame of ~130 bits at 1 Mbit/s (0.13 ms) plus the board's handling
    # (~0.02 ms) bring it to the board, whose 10 kHz current loop takes the
    # new set-point at its next cycle (0-0.1 ms, 0.05 on average): it acts
    # from t + 0.2 ticks on, and so shapes the observation of t+1
    command_latency: {ticks: 0.2}
    # estimate: the boards sample and send on their own 1 kHz clock, whose
    # phase against the driver's loop is arbitrary (uniform over a tick, per
    # board and rollout), and the sample's frame takes ~0.15 ms to reach the
    # driver (as above): the latest sample is 0.15-1.15 ticks old. The two
    # clocks are crystals of ~+-50 ppm each, so the phase walks at up to
    # 1e-4 ticks per tick (about a tick over a 15 s rollout), wrapping around
    measurement_latency: {min_ticks: 0.15, max_ticks: 1.15, clock_drift: 1.0e-4}
    # estimate: a real-time loop's frames land up to ~50 us late (spread, in
    # ticks, uniform) and the bus loses about one frame in 10^4 (the motors
    # of that board then hold their last command for the tick)
    loop_jitter: {spread: 0.05, missed_fraction: 1.0e-4}
    # data sheet: 20000 counts per motor revolution (AEDT-9810, 5000 pulses x 4),
    # / 9 at the joint: 2 pi / 180000 = 3.4907e-5 rad per count
    encoder: {counts_per_motor_revolution: 20000}
    # estimate: the board differences successive encoder counts (0.035 rad/s per
    # count at 1 kHz) and low-passes them; a 1 ms time constant keeps the lag at
    # one tick
    velocity_estimate: {filter_time_constant: 0.001}           # s
    # estimate: current-sensor noise
    torque_noise: {std: 0.002}                                 # Nm
    # The motors warm up over a session of 4 x 50 rollouts (~1 h). Copper loss
    # R i^2 (winding_resistance: estimate, ~0.3 ohm) heats each motor through
    # thermal_resistance (estimate, ~6 K/W for a 53 g outrunner in still air)
    # with thermal_time_constant (estimate: ~22 J/K of copper and iron x 6 K/W);
    # the torque constant follows the NdFeB magnets' remanence (material fact:
    # -0.11 to -0.12 %/K), the friction the grease (estimate: -1 %/K); pause:
    # the reset between rollouts (estimate). The recording order is an
    # assumption (the release does not state it): in index order, block by block
    session_drift: {winding_resistance: 0.3, thermal_resistance: 6.0, thermal_time_constant: 130.0,
                    torque_constant_per_kelvin: -0.0012, friction_per_kelvin: -0.01, pause: 5.0}

safety:
  max_torque: 0.36                           # Nm
  kd: [0.08, 0.08, 0.04]                     # Nms/rad
  soft_lower: [-1.6, -1.4, -3.1]             # rad
  soft_upper: [1.6, 4.5, 3.1]                # rad
  limit_kp: 2.0                              # Nm/rad pull back beyond a soft limit
  limit_kd: 0.02                             # Nms/rad

controllers:
  Sines:       # closed loop, eq. (4); block order = distributions order
    kp: [6.0, 6.0, 6.0]
    kd: [0.03, 0.03, 0.03]
    n_components: 3
    frequency: {low: [0.0, 23.5619449], high: [23.5619449, 47.1238898]}   # rad/s: [0, 7.5 pi), [7.5 pi, 15 pi)
    range:
      left: {center: [-0.4, 0.7, -1.4], amplitude: [0.4, 0.5, 0.6]}
      full: {center: [0.0, 0.7, -1.4], amplitude: [0.9, 0.9, 1.1]}
    distributions:                # (range, frequency) per block
      - [left, low]
      - [left, high]
      - [full, low]
      - [full, high]
  GPs:         # open loop, eq. (3)
    length_scale: {low: [16, 64], high: [64, 255]}      # steps
    std: {low: [0.015, 0.06], high: [0.06, 0.24]}       # Nm
    distributions:                # (length scale, std) per block
      - [low, low]
      - [low, high]
      - [high, low]
      - [high, high]

twin:
  viscous_friction: [0.01, 0.01, 0.01]       # Nms/rad, as the published twin

benchmark:
  # Training blocks, in turn: models are trained on each listed block's
  # training rollouts and tested on its own test rollouts (iid) and the other
  # blocks' (transfer). 0 is the paper's (Sines: left/low); the report's
  # paper tables use the first listed. [0, 1, 2, 3] is the full rotation
  # (paper.yaml); the default budget trains on block 0 only (time).
  train_blocks: [0]
  datasets: [Sines]
  variants: [real, sim]
  horizons: [1, 10, 100, 1000]
  histories: [1, 10]
  averaging: [true, false]

training:
  seed: 0                  # every method's generators are seeded from this
  validation_stride: 5     # score validation on every k-th start index

# One block per method (registry name). variants: where it runs (the paper ran
# EQL on real data only). Optional horizons / histories / averaging narrow the
# benchmark grid for that method; asking for a setting the method does not
# support is refused before any job runs. hyperparameters go to the method's
# constructor. The default budget trims them; paper.yaml restores the paper's.
methods:
  linear:
    variants: [real, sim]
    # Least squares (ridge 0; the jitter only keeps Cholesky defined). The Gram
    # matrix costs windows x (d+1)^2 flops: 1000 GFLOP buys every window at
    # p <= 100 and ~100k of ~494k at p = 1000 raw (d = 3118), about a minute.
    hyperparameters: {ridge: 0.0, jitter: 1.0e-12, batch_size: 8192, max_windows: null,
                      gram_budget_gflop: 1000}
  linear-sgd:
    variants: [real, sim]
    # epochs of 200 batches, each followed by a validation check; the plateau
    # rule (methods/plateau.py) cuts the lr and stops the fit
    hyperparameters: {lr: 0.01, batch_size: 512, max_epochs: 200, max_batches_per_epoch: 200,
                      validation_windows: 20000, patience: 5, lr_factor: 0.3, lr_cuts: 2, min_delta: 0.002,
                      weight_average: 0.999}
  nn:
    variants: [real, sim]
    hyperparameters:
      grid: {lr: [0.003], l2: [0.0001], layers: [2], units: [128]}   # one point; paper grid in paper.yaml
      batch_size: 512
      # an "epoch" of 200 batches (102,400 of ~530k training windows), each
      # followed by a validation check; training ends by the plateau rule
      # (methods/plateau.py), max_epochs is the rarely reached cap
      max_batches_per_epoch: 200
      max_epochs: 300
      patience: 5
      lr_factor: 0.3
      lr_cuts: 2
      min_delta: 0.002
      weight_average: 0.999           # validate and keep the average of the last ~1000 steps' weights
      max_validation_windows: null    # training.validation_stride already thins validation
      cache_mb: 1024                  # windows gathered once when they fit (all cells but p = 1000 raw)
      device: auto
  nn-ensemble:
    # n_members nn models seeded seed, seed + 1, ...: the members' mean and
    # variance, a distribution whose calibration the report scores. Each
    # member costs one nn fit, so the default budget runs one history and
    # raw inputs (the nn cells of the paper's best labels, nn-his10).
    # Its other hyper-parameters are nn's entry's (the class takes them,
    # methods.inherit; one given here overrides nn's), so member 0 is the
    # cell's nn model, taken over (the same seed and hyper-parameters); the
    # other members train stacked, as one network.
    variants: [real]
    histories: [10]
    averaging: [false]
    hyperparameters:
      n_members: 5
  svgp:
    variants: [real, sim]
    # optimizer collapsed: Z, the kernels and the noise by L-BFGS-B on the
    # collapsed bound of n_subsample training windows, checked on validation
    # every eval_every iterations and stopped by the plateau rule; then the
    # optimal q(u) over all training windows (methods/svgp.py). The 4x check
    # (4x n_subsample, max_iterations and patience) is docs/convergence.md.
    # Minibatch natural gradients (optimizer: stochastic, paper.yaml's Adam)
    # needed thousands of 0.1-0.3 s steps per cell to converge.
    hyperparameters: {optimizer: collapsed, n_subsample: 2048, max_iterations: 5000, tolerance: 1.0e-7,
                      train_inducing: true, n_inducing: 64, eval_every: 20, patience: 5, min_delta: 0.002,
                      n_eval: 2048, lengthscale: 1.0, noise_variance: 0.1, predict_batch: 1024,
                      init: kmeans, device: auto}   # paper: 1000 inducing points
  eql:
    variants: [real]                  # the paper ran EQL on real data only
    averaging: [true]
    hyperparameters:
      grid: {lr: [0.01], layers: [2], unit_groups: [10], l0_lambda: [0.001]}
      epochs_phase1: 150              # the most epochs per phase; each ends by the plateau rule
      epochs_phase2: 150
      patience: 5
      lr_factor: 0.3
      lr_cuts: 2
      min_delta: 0.002
      division_threshold: 0.1
      batch_size: 512
      adam_beta1: 0.9
      max_batches_per_epoch: 200
      weight_average: 0.999
      max_validation_windows: null
      cache_mb: 1024
      device: auto
  sysid-cad:
    variants: [real, sim]
    histories: [1]
    averaging: [false]
    hyperparameters: {dt: 0.001, viscous_friction: 0.01}
  sysid-ls:
    variants: [real, sim]
    histories: [1]
    averaging: [false]
    hyperparameters: {dt: 0.001, smoothing_sigma: 1.0, cut_fraction: 0.1,
                      n_samples: 100000, regularization: 1.0e-8}
  sysid-lmi:
    variants: [real, sim]
    histories: [1]
    averaging: [false]
    hyperparameters: {dt: 0.001, smoothing_sigma: 1.0, cut_fraction: 0.1,
                      n_samples: 100000, regularization: 1.0e-8,
                      solver: CLARABEL, mass_bounds: [0.01, 0.5]}

evaluation:
  # Every k-th shared start index t = 9 .. T-1001 (the same k for every method,
  # recorded with the results). Paper: 1. Trimmed here for time.
  stride: 10
  # Registered metrics (transdyn.evaluation.metrics) computed per test rollout;
  # "mae" is the paper's eq. (2). Every one goes into the errors files, the
  # tables, the report and MLflow.
  # nll, coverage50, coverage90, sharpness score a predicted distribution:
  # computed for the methods that predict one (svgp, nn-ensemble) only.
  metrics: [mae, rmse, nll, coverage50, coverage90, sharpness]
  # Covariate shift between training and test windows (rule shift): unbiased
  # MMD^2 on this many seeded windows of each side, with a permutation test.
  shift: {n_samples: 500, n_permutations: 200}
  # Recursive rollouts (rule rollout): every p = 1 model fed its own
  # predictions to these horizons, on the same start indices, ranked as
  # "rec-<method>" beside the direct models; [] switches them off.
  recursive: {horizons: [10, 100]}

tracking:
  enabled: true      # false: the science without MLflow (no store, no runs)
  uri: null          # MLFLOW_TRACKING_URI wins; default sqlite:///<cwd>/results/mlflow/mlflow.db
  max_wait_s: 30     # longest a job waits on an unreachable or failing store before giving up on it
  ui: "http://127.0.0.1:5000"   # where `mlflow ui` serves, for the report's links

report:
  n_bootstrap: 1000  # bootstrap resamples of test rollouts for the Kendall tau interval
  rank_metric: mae   # what Figures 4 and 5, the Kendall tau and the findings use (the paper: eq. (2), mae)
  # bench/bench_convergence.py's record: 4x the maximum and the patience, per
  # learner and sample cell; the convergence table shows the worst gap measured
  # at exactly this run's hyper-parameters (none: "not checked")
  convergence_check: docs/convergence_check.csv

figures:
  rollout: 0                                 # which rollout of each block is plotted
