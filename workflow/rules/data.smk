# Stages 1-4: acquire, twin, split, normalize (+ the data figures), under R = results/<label>.


rule acquire:
    output:
        npz=f"{R}/data/real/{{dataset}}_full.npz",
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
        "../scripts/acquire.py"


rule twin:
    input:
        f"{R}/data/real/{{dataset}}_full.npz",
    output:
        npz=f"{R}/data/sim/{{dataset}}_full.npz",
        meta=f"{R}/data/sim/{{dataset}}_full.meta.json",
    params:
        twin=config["twin"],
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
        "../scripts/twin.py"


rule split:
    input:
        f"{R}/data/{{variant}}/{{dataset}}_full.npz",
    output:
        expand(f"{R}/data/{{{{variant}}}}/splits/{{{{dataset}}}}_{{split}}.npz", split=SPLITS),
    params:
        layout=config["layout"],
        data=config["data"],
    conda:
        "../../envs/transdyn.yaml"
    log:
        f"{R}/logs/split/{{variant}}_{{dataset}}.log",
    benchmark:
        f"{R}/benchmarks/split/{{variant}}_{{dataset}}.tsv"
    script:
        "../scripts/split.py"


rule split_block:
    # The training and validation splits of a rotation block (benchmark.
    # train_blocks): a rule of its own, so that adding a block leaves block 0's
    # splits, and every model trained on them, untouched.
    wildcard_constraints:
        block=r"[1-9]\d*",
    input:
        f"{R}/data/{{variant}}/{{dataset}}_full.npz",
    output:
        training=f"{R}/data/{{variant}}/splits/{{dataset}}_training_b{{block}}.npz",
        validation=f"{R}/data/{{variant}}/splits/{{dataset}}_validation_b{{block}}.npz",
    params:
        layout=config["layout"],
        data=config["data"],
    conda:
        "../../envs/transdyn.yaml"
    log:
        f"{R}/logs/split_block/{{variant}}_{{dataset}}_b{{block}}.log",
    benchmark:
        f"{R}/benchmarks/split_block/{{variant}}_{{dataset}}_b{{block}}.tsv"
    script:
        "../scripts/split_block.py"


rule normalize:
    input:
        training_split_file,
    output:
        expand(
            f"{R}/data/{{{{variant}}}}/normalization/{{{{dataset}}}}_b{{{{block}}}}_{CELL}.npz",
            zip,
            **normalization_grid(),
        ),
    params:
        settings=normalization_settings(),
    conda:
        "../../envs/transdyn.yaml"
    log:
        f"{R}/logs/normalize/{{variant}}_{{dataset}}_b{{block}}.log",
    benchmark:
        f"{R}/benchmarks/normalize/{{variant}}_{{dataset}}_b{{block}}.tsv"
    script:
        "../scripts/normalize.py"


rule data_figures:
    wildcard_constraints:
        dataset="Sines",
    input:
        real=f"{R}/data/real/{{dataset}}_full.npz",
        sim=f"{R}/data/sim/{{dataset}}_full.npz",
    output:
        figure2=report(
            f"{R}/figures/figure2_{{dataset}}.png",
            caption="../report/figure2.rst",
            category="Data",
        ),
        overlay=report(
            f"{R}/figures/twin_overlay_{{dataset}}.png",
            caption="../report/twin_overlay.rst",
            category="Data",
        ),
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
        "../scripts/data_figures.py"


rule manifest:
    # sha256, size, origin and producing config keys of every data file, for
    # the report, the MLflow runs' tags and `transdyn verify`
    input:
        full_recordings(),
        split_files(),
        normalization_files(),
    output:
        f"{R}/manifest.json",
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
        "../scripts/manifest.py"
