$schema: "https://json-schema.org/draft/2020-12/schema"
description: transdyn workflow configuration (workflow/config/config.yaml and its overlays)
type: object
additionalProperties: false
required: [budget, data, layout, emulator, safety, controllers, twin, benchmark, training, methods, evaluation, tracking, report, figures]

$defs:
  vec3:
    type: array
    items: {type: number}
    minItems: 3
    maxItems: 3
  nonneg3:
    type: array
    items: {type: number, minimum: 0}
    minItems: 3
    maxItems: 3
  positive3:
    type: array
    items: {type: number, exclusiveMinimum: 0}
    minItems: 3
    maxItems: 3
  interval:
    type: array
    items: {type: number}
    minItems: 2
    maxItems: 2
  positive_int: {type: integer, minimum: 1}
  sine_range:
    type: object
    additionalProperties: false
    required: [center, amplitude]
    properties:
      center: {$ref: "#/$defs/vec3"}
      amplitude: {$ref: "#/$defs/nonneg3"}

properties:
  reference:
    description: "a reference (transdyn reference export results/<name>; a path relative to the repository): its methods' rows are read from it and rank beside this run's, which trains only the others; null or absent: none"
    type: [string, "null"]

  budget:
    description: name of the budget, printed in the report next to every figure
    type: string
    enum: [smoke, quick, default, paper]

  data:
    type: object
    additionalProperties: false
    required: [source, name, datasets, local_dir, max_bytes, splits, twin, edmond]
    properties:
      source:
        description: where the real recordings come from
        type: string
        enum: [emulator, edmond, local]
      name:
        description: results go to results/<name>/ (null = the source's name)
        type: [string, "null"]
        pattern: "^[A-Za-z0-9][A-Za-z0-9_.-]*$"
      datasets:
        type: array
        items: {type: string, enum: [Sines, GPs]}
        minItems: 1
        uniqueItems: true
      local_dir: {type: [string, "null"]}
      max_bytes:
        description: largest recording accepted (bytes of array data, from the member headers)
        type: integer
        minimum: 1
      splits:
        description: derive the splits from the _full files, or use the release's split files
        type: string
        enum: [derive, release]
      twin:
        description: simulate the CAD twin, or use the release's Sim_Sines_* files
        type: string
        enum: [simulate, release]
      edmond:
        type: object
        additionalProperties: false
        required: [doi, base_url, sha256, cache_dir, timeout_s, retries, allow_http]
        properties:
          doi: {type: string, pattern: "^10\\.[0-9]+/\\S+$"}
          base_url: {type: string, pattern: "^https?://"}
          sha256:
            description: pinned sha256 per release file name
            type: object
            additionalProperties: false
            patternProperties:
              "^(Sim_)?(Sines|GPs)_(full|training|validation|test_iid|test_transfer_[1-3])\\.npz$":
                type: [string, "null"]
                pattern: "^[0-9a-f]{64}$"
          cache_dir: {type: string}
          timeout_s: {type: number, exclusiveMinimum: 0}
          retries: {type: integer, minimum: 0}
          allow_http: {type: boolean, description: "accept a plain-http base_url"}

  layout:
    type: object
    additionalProperties: false
    required: [n_blocks, n_test, n_validation, n_training, n_steps_recorded, n_prefix]
    properties:
      n_blocks: {type: integer, const: 4, description: "one block per controller distribution; block 0 trains"}
      n_test: {$ref: "#/$defs/positive_int"}
      n_validation: {$ref: "#/$defs/positive_int"}
      n_training: {$ref: "#/$defs/positive_int"}
      n_steps_recorded: {type: integer, minimum: 1100}
      n_prefix: {type: integer, minimum: 0}

  emulator:
    type: object
    additionalProperties: false
    required: [seed, dt, initial_position, max_current, motor_torque_constant, gear_ratio, boards, effects]
    properties:
      seed: {type: integer, minimum: 0}
      dt: {type: number, exclusiveMinimum: 0}
      initial_position: {$ref: "#/$defs/vec3"}
      max_current: {type: number, exclusiveMinimum: 0}
      motor_torque_constant: {type: number, exclusiveMinimum: 0}
      gear_ratio: {type: number, exclusiveMinimum: 0}
      boards:
        description: the motor board of each joint (one bus frame per board and tick)
        type: array
        minItems: 3
        maxItems: 3
        items: {type: integer, minimum: 0}
      effects:
        description: one entry per effect (docs/robot-and-emulator.md); false switches it off
        type: object
        additionalProperties: false
        required: [link_parameters, rotor_inertia, viscous_friction, coulomb_friction, stiction,
                   position_friction, presliding, current_loop, torque_constant, torque_constant_droop,
                   cogging, belt_compliance, hard_stops, command_latency, measurement_latency, loop_jitter,
                   encoder, velocity_estimate, torque_noise, session_drift]
        properties:
          link_parameters:
            oneOf: [{const: false}, {type: object, additionalProperties: false, required: [scale_std],
                    properties: {scale_std: {type: number, exclusiveMinimum: 0, maximum: 0.5}}}]
          rotor_inertia:
            oneOf: [{const: false}, {type: object, additionalProperties: false, required: [inertia],
                    properties: {inertia: {$ref: "#/$defs/positive3"}}}]
          viscous_friction:
            oneOf: [{const: false}, {type: object, additionalProperties: false, required: [coefficient],
                    properties: {coefficient: {$ref: "#/$defs/nonneg3"}}}]
          coulomb_friction:
            oneOf: [{const: false}, {type: object, additionalProperties: false, required: [torque, velocity_scale],
                    properties: {torque: {$ref: "#/$defs/nonneg3"},
                                 velocity_scale: {type: number, exclusiveMinimum: 0}}}]
          stiction:
            oneOf: [{const: false}, {type: object, additionalProperties: false,
                    required: [breakaway_ratio, stribeck_velocity],
                    properties: {breakaway_ratio: {type: number, minimum: 1},
                                 stribeck_velocity: {type: number, exclusiveMinimum: 0}}}]
          position_friction:
            oneOf: [{const: false}, {type: object, additionalProperties: false,
                    required: [modulation, periods_per_joint_revolution],
                    properties: {modulation: {type: number, minimum: 0, maximum: 1},
                                 periods_per_joint_revolution: {type: number, minimum: 0}}}]
          presliding:
            oneOf: [{const: false}, {type: object, additionalProperties: false,
                    required: [stiffness, damping, damping_velocity],
                    properties: {stiffness: {$ref: "#/$defs/positive3"}, damping: {$ref: "#/$defs/nonneg3"},
                                 damping_velocity: {type: number, exclusiveMinimum: 0}}}]
          current_loop:
            oneOf: [{const: false}, {type: object, additionalProperties: false, required: [time_constant],
                    properties: {time_constant: {type: number, exclusiveMinimum: 0}}}]
          torque_constant:
            oneOf: [{const: false}, {type: object, additionalProperties: false, required: [ratio],
                    properties: {ratio: {type: number, exclusiveMinimum: 0}}}]
          torque_constant_droop:
            oneOf: [{const: false}, {type: object, additionalProperties: false, required: [fraction],
                    properties: {fraction: {type: number, minimum: 0, maximum: 0.9}}}]
          cogging:
            oneOf: [{const: false}, {type: object, additionalProperties: false,
                    required: [torque, periods_per_motor_revolution, harmonics],
                    properties: {torque: {type: number, minimum: 0},
                                 periods_per_motor_revolution: {type: number, minimum: 0},
                                 harmonics: {type: array, minItems: 1, maxItems: 10,
                                             items: {type: number, minimum: 0}}}}]
          belt_compliance:
            oneOf: [{const: false}, {type: object, additionalProperties: false,
                    required: [stiffness, damping_ratio, substeps],
                    properties: {stiffness: {$ref: "#/$defs/positive3"},
                                 damping_ratio: {type: number, minimum: 0},
                                 substeps: {type: integer, minimum: 1, maximum: 100}}}]
          hard_stops:
            oneOf: [{const: false}, {type: object, additionalProperties: false,
                    required: [margin, stiffness, damping],
                    properties: {margin: {$ref: "#/$defs/nonneg3"},
                                 stiffness: {type: number, exclusiveMinimum: 0},
                                 damping: {type: number, minimum: 0}}}]
          command_latency:
            oneOf: [{const: false}, {type: object, additionalProperties: false, required: [ticks],
                    properties: {ticks: {type: number, minimum: 0, maximum: 10}}}]
          measurement_latency:
            oneOf: [{const: false}, {type: object, additionalProperties: false,
                    required: [min_ticks, max_ticks, clock_drift],
                    properties: {min_ticks: {type: number, minimum: 0, maximum: 10},
                                 max_ticks: {type: number, minimum: 0, maximum: 10},
                                 clock_drift: {type: number, minimum: 0, maximum: 0.1}}}]
          loop_jitter:
            oneOf: [{const: false}, {type: object, additionalProperties: false, required: [spread, missed_fraction],
                    properties: {spread: {type: number, minimum: 0, maximum: 1},
                                 missed_fraction: {type: number, minimum: 0, maximum: 0.5}}}]
          encoder:
            oneOf: [{const: false}, {type: object, additionalProperties: false,
                    required: [counts_per_motor_revolution],
                    properties: {counts_per_motor_revolution: {type: integer, minimum: 1}}}]
          velocity_estimate:
            oneOf: [{const: false}, {type: object, additionalProperties: false, required: [filter_time_constant],
                    properties: {filter_time_constant: {type: number, exclusiveMinimum: 0}}}]
          torque_noise:
            oneOf: [{const: false}, {type: object, additionalProperties: false, required: [std],
                    properties: {std: {type: number, minimum: 0}}}]
          session_drift:
            oneOf: [{const: false}, {type: object, additionalProperties: false,
                    required: [winding_resistance, thermal_resistance, thermal_time_constant,
                               torque_constant_per_kelvin, friction_per_kelvin, pause],
                    properties: {winding_resistance: {type: number, minimum: 0},
                                 thermal_resistance: {type: number, minimum: 0},
                                 thermal_time_constant: {type: number, exclusiveMinimum: 0},
                                 torque_constant_per_kelvin: {type: number},
                                 friction_per_kelvin: {type: number},
                                 pause: {type: number, minimum: 0}}}]

  safety:
    type: object
    additionalProperties: false
    required: [max_torque, kd, soft_lower, soft_upper, limit_kp, limit_kd]
    properties:
      max_torque: {type: number, exclusiveMinimum: 0}
      kd: {$ref: "#/$defs/nonneg3"}
      soft_lower: {$ref: "#/$defs/vec3"}
      soft_upper: {$ref: "#/$defs/vec3"}
      limit_kp: {type: number, minimum: 0}
      limit_kd: {type: number, minimum: 0}

  controllers:
    type: object
    additionalProperties: false
    required: [Sines, GPs]
    properties:
      Sines:
        type: object
        additionalProperties: false
        required: [kp, kd, n_components, frequency, range, distributions]
        properties:
          kp: {$ref: "#/$defs/nonneg3"}
          kd: {$ref: "#/$defs/nonneg3"}
          n_components: {$ref: "#/$defs/positive_int"}
          frequency:
            type: object
            additionalProperties: false
            required: [low, high]
            properties:
              low: {$ref: "#/$defs/interval"}
              high: {$ref: "#/$defs/interval"}
          range:
            type: object
            additionalProperties: false
            required: [left, full]
            properties:
              left: {$ref: "#/$defs/sine_range"}
              full: {$ref: "#/$defs/sine_range"}
          distributions:
            type: array
            minItems: 4
            maxItems: 4
            items:
              type: array
              prefixItems: [{enum: [left, full]}, {enum: [low, high]}]
              minItems: 2
              maxItems: 2
      GPs:
        type: object
        additionalProperties: false
        required: [length_scale, std, distributions]
        properties:
          length_scale:
            type: object
            additionalProperties: false
            required: [low, high]
            properties:
              low: {$ref: "#/$defs/interval"}
              high: {$ref: "#/$defs/interval"}
          std:
            type: object
            additionalProperties: false
            required: [low, high]
            properties:
              low: {$ref: "#/$defs/interval"}
              high: {$ref: "#/$defs/interval"}
          distributions:
            type: array
            minItems: 4
            maxItems: 4
            items:
              type: array
              prefixItems: [{enum: [low, high]}, {enum: [low, high]}]
              minItems: 2
              maxItems: 2

  twin:
    type: object
    additionalProperties: false
    required: [viscous_friction]
    properties:
      viscous_friction: {$ref: "#/$defs/nonneg3"}

  benchmark:
    type: object
    additionalProperties: false
    required: [datasets, variants, horizons, histories, averaging]
    properties:
      train_blocks:
        type: array
        items: {type: integer, minimum: 0}
        minItems: 1
        uniqueItems: true
      datasets:
        type: array
        items: {type: string, enum: [Sines, GPs]}
        minItems: 1
        uniqueItems: true
      variants:
        type: array
        items: {type: string, enum: [real, sim]}
        minItems: 1
        uniqueItems: true
      horizons:
        type: array
        items: {type: integer, enum: [1, 10, 100, 1000]}
        minItems: 1
        uniqueItems: true
      histories:
        type: array
        items: {type: integer, enum: [1, 10]}
        minItems: 1
        uniqueItems: true
      averaging:
        type: array
        items: {type: boolean}
        minItems: 1
        uniqueItems: true

  training:
    type: object
    additionalProperties: false
    required: [seed, validation_stride]
    properties:
      seed: {type: integer, minimum: 0}
      validation_stride: {$ref: "#/$defs/positive_int"}

  methods:
    description: one block per registered method (transdyn.methods.REGISTRY)
    type: object
    additionalProperties:
      type: object
      additionalProperties: false
      required: [variants, hyperparameters]
      properties:
        variants:
          type: array
          items: {type: string, enum: [real, sim]}
          uniqueItems: true
        horizons:
          type: array
          items: {type: integer, enum: [1, 10, 100, 1000]}
          uniqueItems: true
        histories:
          type: array
          items: {type: integer, enum: [1, 10]}
          uniqueItems: true
        averaging:
          type: array
          items: {type: boolean}
          uniqueItems: true
        hyperparameters: {type: object}

  evaluation:
    type: object
    additionalProperties: false
    required: [stride, metrics, shift]
    properties:
      stride: {$ref: "#/$defs/positive_int"}
      shift:
        description: covariate shift of each test split (rule shift)
        type: object
        additionalProperties: false
        required: [n_samples, n_permutations]
        properties:
          n_samples: {type: integer, minimum: 10}
          n_permutations: {type: integer, minimum: 1}
      recursive:
        description: recursive rollouts of every one-step (p = 1) model (rule rollout)
        type: object
        additionalProperties: false
        required: [horizons]
        properties:
          horizons:
            type: array
            uniqueItems: true
            items: {type: integer, enum: [10, 100, 1000]}
      metrics:
        type: array
        minItems: 1
        uniqueItems: true
        items: {type: string}
        description: registered metric names (transdyn.evaluation.metrics), e.g. [mae, rmse]

  tracking:
    type: object
    additionalProperties: false
    required: [enabled, uri, ui, max_wait_s]
    properties:
      enabled: {type: boolean, description: "false: run without MLflow"}
      max_wait_s: {type: number, exclusiveMinimum: 0}
      uri: {type: [string, "null"]}
      ui: {type: string}

  report:
    type: object
    additionalProperties: false
    required: [n_bootstrap, rank_metric]
    properties:
      n_bootstrap: {type: integer, minimum: 0}
      rank_metric: {type: string, description: "one of evaluation.metrics: what Figures 4-5, tau and the findings use"}
      convergence_check: {type: ["string", "null"], description: "bench_convergence's record (CSV, relative to the repository) joined to the convergence table; null: none"}

  figures:
    type: object
    additionalProperties: false
    required: [rollout]
    properties:
      rollout: {type: integer, minimum: 0}
