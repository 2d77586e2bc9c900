# Stages 1-4: acquire, twin, split, normalize (+ the data figures), under R = results/<label>.


rule acquire:
    output:
        dest=f"{R}/data/real/{{dataset}}_full.npz",
        meta=f"{R}/data/real/{{dataset}}_full.meta.json",
    params:
        config=data_params,
    conda:
        "../../envs/transdyn.yaml"
    log:
        f"{R}/logs/acquire/{{dataset}}.log",
    benchmark:
        f"{R}/benchmarks/acquire/{{dataset}}.tsv"
    script:
        "../scripts/stage.py"


rule twin:
    input:
        recording=f"{R}/data/real/{{dataset}}_full.npz",
    output:
        npz=f"{R}/data/sim/{{dataset}}_full.npz",
        meta=f"{R}/data/sim/{{dataset}}_full.meta.json",
    params:
        twin_options=config["twin"],
        dt=config["emulator"]["dt"],
        data=config["data"],
        layout=config["layout"],
    conda:
        "../../envs/transdyn.yaml"
    log:
        f"{R}/logs/twin/{{dataset}}.log",
    benchmark:
        f"{R}/benchmarks/twin/{{dataset}}.tsv"
    script:
        "../scripts/stage.py"


rule split:
    input:
        recording=f"{R}/data/{{variant}}/{{dataset}}_full.npz",
    output:
        splits=expand(f"{R}/data/{{{{variant}}}}/splits/{{{{dataset}}}}_{{split}}.npz", split=SPLITS),
    params:
        out_dir=splits_dir,
        layout=config["layout"],
        data=config["data"],
    conda:
        "../../envs/transdyn.yaml"
    log:
        f"{R}/logs/split/{{variant}}_{{dataset}}.log",
    benchmark:
        f"{R}/benchmarks/split/{{variant}}_{{dataset}}.tsv"
    script:
        "../scripts/stage.py"


rule split_block:
    # The training and validation splits of a rotation block (benchmark.
    # train_blocks): a rule of its own, so that adding a block leaves block 0's
    # splits, and every model trained on them, untouched.
    wildcard_constraints:
        block=r"[1-9]\d*",
    input:
        recording=f"{R}/data/{{variant}}/{{dataset}}_full.npz",
    output:
        training=f"{R}/data/{{variant}}/splits/{{dataset}}_training_b{{block}}.npz",
        validation=f"{R}/data/{{variant}}/splits/{{dataset}}_validation_b{{block}}.npz",
    params:
        out_dir=splits_dir,
        layout=config["layout"],
        data=config["data"],
    conda:
        "../../envs/transdyn.yaml"
    log:
        f"{R}/logs/split_block/{{variant}}_{{dataset}}_b{{block}}.log",
    benchmark:
        f"{R}/benchmarks/split_block/{{variant}}_{{dataset}}_b{{block}}.tsv"
    script:
        "../scripts/stage.py"


rule normalize:
    input:
        training=training_split_file,
    output:
        normalization=expand(
            f"{R}/data/{{{{variant}}}}/normalization/{{{{dataset}}}}_b{{{{block}}}}_{CELL}.npz",
            zip,
            **normalization_grid(),
        ),
    params:
        cells=normalization_cells(),
    conda:
        "../../envs/transdyn.yaml"
    log:
        f"{R}/logs/normalize/{{variant}}_{{dataset}}_b{{block}}.log",
    benchmark:
        f"{R}/benchmarks/normalize/{{variant}}_{{dataset}}_b{{block}}.tsv"
    script:
        "../scripts/stage.py"


rule data_figures:
    wildcard_constraints:
        dataset="Sines",
    input:
        real=f"{R}/data/real/{{dataset}}_full.npz",
        sim=f"{R}/data/sim/{{dataset}}_full.npz",
    output:
        figure2_path=declared("figure2"),
        overlay_path=declared("twin_overlay"),
    params:
        layout=config["layout"],
        distributions=config["controllers"]["Sines"]["distributions"],
        rollout=config["figures"]["rollout"],
        source=config["data"]["source"],
    conda:
        "../../envs/transdyn.yaml"
    log:
        f"{R}/logs/data_figures/{{dataset}}.log",
    benchmark:
        f"{R}/benchmarks/data_figures/{{dataset}}.tsv"
    script:
        "../scripts/stage.py"


rule manifest:
    # sha256, size, origin and producing config keys of every data file, for
    # the report, the MLflow runs' tags and `transdyn verify`
    input:
        files=full_recordings() + split_files() + normalization_files(),
    output:
        manifest=f"{R}/manifest.json",
    params:
        # the sections data files depend on: a method's settings do not touch it
        config={key: config[key] for key in DATA_CONFIG_SECTIONS + ("twin", "benchmark")},
    conda:
        "../../envs/transdyn.yaml"
    log:
        f"{R}/logs/manifest/manifest.log",
    benchmark:
        f"{R}/benchmarks/manifest/manifest.tsv"
    script:
        "../scripts/stage.py"
