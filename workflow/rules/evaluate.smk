# Stages 6-7: evaluate every model per test split, log every
# model's MLflow run in one tracking job, then aggregate figures, tables, the
# report and its run.


rule evaluate:
    input:
        unpack(test_split_files),
        # the model's own training data: only named in its run record, so
        # that its MLflow run carries their hashes
        unpack(training_inputs),
        model=MODEL,
    output:
        errors=f"{ERRORS}.npz",
        record=f"{ERRORS}.record.json",
    params:
        context=evaluation_context(),
        # which block's test rollouts each test role holds
        test_blocks=test_blocks,
    threads: 1
    resources:
        mem_mb=mem_mb_of("evaluate"),
    conda:
        "../../envs/transdyn.yaml"
    log:
        f"{R}/logs/evaluate/{{method}}_{JOB}.log",
    benchmark:
        f"{R}/benchmarks/evaluate/{{method}}_{JOB}.tsv"
    script:
        "../scripts/stage.py"


rule track:
    # The only job that writes model runs: it creates and migrates the store
    # and its experiments, then logs one run per record (unchanged records
    # keep their runs). One writer, one MLflow import; the database itself is
    # never a rule input.
    input:
        records=errors_files(".record.json"),
        manifest=MANIFEST,
        # the store check's finding that the store lacks runs (common.smk)
        store_check=store_check_input,
    output:
        runs=RUNS,
    params:
        tracking=config["tracking"],
        results_name=results_name(config),
        datasets=config["benchmark"]["datasets"],
    threads: 1
    resources:
        mem_mb=mem_mb_of("track"),
    conda:
        "../../envs/transdyn.yaml"
    log:
        f"{R}/logs/track/track.log",
    benchmark:
        f"{R}/benchmarks/track/track.tsv"
    script:
        "../scripts/stage.py"


rule shift:
    input:
        unpack(test_split_files),
        training=training_split_file,
        normalization=normalization_outputs(),
    output:
        table=SHIFT,
    params:
        test_blocks=test_blocks,
        cells=normalization_cells(),
        shift_options=config["evaluation"]["shift"],
        stride=config["evaluation"]["stride"],
        seed=config["training"]["seed"],
    threads: 1
    resources:
        mem_mb=mem_mb_of("shift"),
    conda:
        "../../envs/transdyn.yaml"
    log:
        f"{R}/logs/shift/{{variant}}_{{dataset}}_b{{block}}.log",
    benchmark:
        f"{R}/benchmarks/shift/{{variant}}_{{dataset}}_b{{block}}.tsv"
    script:
        "../scripts/stage.py"


rule aggregate:
    input:
        errors=errors_files(),
        shift=shift_files(),
        runs=RUNS,
        manifest=MANIFEST,
        # bench_convergence's record: the 4x check beside each method's in-run verdicts
        check=convergence_check(),
        # the reference whose methods' rows rank beside this run's (config key reference)
        reference=reference_file(),
    output:
        reported("aggregate"),
    params:
        outputs=report_outputs(),
        captions=report_captions(),
        config=report_config(config),
        # the data the convergence check must have been measured on
        data_digest=recording_digest(config),
    threads: 1
    resources:
        mem_mb=mem_mb_of("aggregate"),
    conda:
        "../../envs/transdyn.yaml"
    log:
        f"{R}/logs/aggregate/aggregate.log",
    benchmark:
        f"{R}/benchmarks/aggregate/aggregate.tsv"
    script:
        "../scripts/stage.py"


rule rollout:
    # a one-step model fed its own predictions to every horizon of
    # evaluation.recursive, in one job (the rollout to the longest passes the others)
    input:
        unpack(test_split_files),
        unpack(one_step_training_inputs),
        model=one_step_model,
    output:
        errors=rollout_outputs(".npz"),
        records=rollout_outputs(".record.json"),
    params:
        context=evaluation_context(),
        test_blocks=test_blocks,
        horizons=recursive_horizons(config),
    threads: 1
    resources:
        mem_mb=mem_mb_of("rollout"),
    conda:
        "../../envs/transdyn.yaml"
    log:
        f"{R}/logs/rollout/{{method}}_{ROLLOUT_JOB}.log",
    benchmark:
        f"{R}/benchmarks/rollout/{{method}}_{ROLLOUT_JOB}.tsv"
    script:
        "../scripts/stage.py"
