# Stages 1-4 of DESIGN.md: acquire, twin, split, normalize (+ the data figures).


rule acquire:
    output:
        npz="results/data/real/{dataset}_full.npz",
        meta="results/data/real/{dataset}_full.meta.json",
    params:
        config=data_params,
    conda:
        "../../envs/transdyn.yaml"
    log:
        "results/logs/acquire/{dataset}.log",
    benchmark:
        "results/benchmarks/acquire/{dataset}.tsv"
    script:
        "../scripts/acquire.py"


rule twin:
    input:
        "results/data/real/{dataset}_full.npz",
    output:
        npz="results/data/sim/{dataset}_full.npz",
        meta="results/data/sim/{dataset}_full.meta.json",
    params:
        twin=config["twin"],
        dt=config["emulator"]["dt"],
    conda:
        "../../envs/transdyn.yaml"
    log:
        "results/logs/twin/{dataset}.log",
    benchmark:
        "results/benchmarks/twin/{dataset}.tsv"
    script:
        "../scripts/twin.py"


rule split:
    input:
        "results/data/{variant}/{dataset}_full.npz",
    output:
        expand("results/data/{{variant}}/splits/{{dataset}}_{split}.npz", split=SPLITS),
    params:
        layout=config["layout"],
    conda:
        "../../envs/transdyn.yaml"
    log:
        "results/logs/split/{variant}_{dataset}.log",
    benchmark:
        "results/benchmarks/split/{variant}_{dataset}.tsv"
    script:
        "../scripts/split.py"


rule normalize:
    input:
        "results/data/{variant}/splits/{dataset}_training.npz",
    output:
        expand(
            "results/data/{{variant}}/normalization/{{dataset}}_p{p}_h{h}_{avg}.npz",
            zip,
            **normalization_grid(),
        ),
    params:
        settings=normalization_settings(),
    conda:
        "../../envs/transdyn.yaml"
    log:
        "results/logs/normalize/{variant}_{dataset}.log",
    benchmark:
        "results/benchmarks/normalize/{variant}_{dataset}.tsv"
    script:
        "../scripts/normalize.py"


rule data_figures:
    wildcard_constraints:
        dataset="Sines",
    input:
        real="results/data/real/{dataset}_full.npz",
        sim="results/data/sim/{dataset}_full.npz",
    output:
        figure2=report(
            "results/figures/figure2_{dataset}.png",
            caption="../report/figure2.rst",
            category="Data",
        ),
        overlay=report(
            "results/figures/twin_overlay_{dataset}.png",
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
        "results/logs/data_figures/{dataset}.log",
    benchmark:
        "results/benchmarks/data_figures/{dataset}.tsv"
    script:
        "../scripts/data_figures.py"
