# Stages 1-4: acquire, twin, split, normalize (+ the data figures), under R = results/<name>.


rule acquire:
    output:
        dest=fill(RECORDING, variant="real"),
        meta=sidecar(fill(RECORDING, variant="real")),
    params:
        config=data_params,
    threads: 1
    resources:
        mem_mb=mem_mb_of("acquire"),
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
        recording=fill(RECORDING, variant="real"),
    output:
        npz=fill(RECORDING, variant="sim"),
        meta=sidecar(fill(RECORDING, variant="sim")),
    params:
        twin_options=config["twin"],
        dt=config["emulator"]["dt"],
        data=config["data"],
        layout=config["layout"],
    threads: 1
    resources:
        mem_mb=mem_mb_of("twin"),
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
        recording=RECORDING,
    output:
        splits=[fill(SPLIT, split=split) for split in SPLITS],
    params:
        layout=config["layout"],
        data=config["data"],
    threads: 1
    resources:
        mem_mb=mem_mb_of("split"),
    conda:
        "../../envs/transdyn.yaml"
    log:
        f"{R}/logs/split/{{variant}}_{{dataset}}.log",
    benchmark:
        f"{R}/benchmarks/split/{{variant}}_{{dataset}}.tsv"
    script:
        "../scripts/stage.py"


use rule split as split_block with:
    # The training and validation splits of a rotation block (benchmark.
    # train_blocks): a rule of its own, so that adding a block leaves block 0's
    # splits, and every model trained on them, untouched.
    wildcard_constraints:
        block=r"[1-9]\d*",
    output:
        training=fill(SPLIT, split="training_b{block}"),
        validation=fill(SPLIT, split="validation_b{block}"),
    resources:
        mem_mb=mem_mb_of("split_block"),
    log:
        f"{R}/logs/split_block/{{variant}}_{{dataset}}_b{{block}}.log",
    benchmark:
        f"{R}/benchmarks/split_block/{{variant}}_{{dataset}}_b{{block}}.tsv"


rule normalize:
    input:
        training=training_split_file,
    output:
        normalization=normalization_outputs(),
    params:
        cells=normalization_cells(),
    threads: 1
    resources:
        mem_mb=mem_mb_of("normalize"),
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
        real=fill(RECORDING, variant="real"),
        sim=fill(RECORDING, variant="sim"),
    output:
        figure2_path=declared("figure2"),
        overlay_path=declared("twin_overlay"),
    params:
        layout=config["layout"],
        distributions=config["controllers"]["Sines"]["distributions"],
        rollout=config["figures"]["rollout"],
        source=config["data"]["source"],
    threads: 1
    resources:
        mem_mb=mem_mb_of("data_figures"),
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
        manifest=MANIFEST,
    params:
        # the sections data files depend on: a method's settings do not touch it
        config={key: config[key] for key in DATA_CONFIG_SECTIONS + ("twin", "benchmark")},
    threads: 1
    resources:
        mem_mb=mem_mb_of("manifest"),
    conda:
        "../../envs/transdyn.yaml"
    log:
        f"{R}/logs/manifest/manifest.log",
    benchmark:
        f"{R}/benchmarks/manifest/manifest.tsv"
    script:
        "../scripts/stage.py"
