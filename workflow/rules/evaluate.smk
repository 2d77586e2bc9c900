# Stages 6-7 of DESIGN.md: evaluate every model per test split (and log its
# MLflow run), then aggregate figures, tables, the report and its run.


rule mlflow_init:
    # The store and its experiments are created once, here, before any
    # parallel job logs; the database itself is never a rule input.
    output:
        "results/mlflow/initialized.json",
    params:
        tracking=config["tracking"],
        datasets=config["benchmark"]["datasets"],
    conda:
        "../../envs/transdyn.yaml"
    log:
        "results/logs/mlflow_init/mlflow_init.log",
    benchmark:
        "results/benchmarks/mlflow_init/mlflow_init.tsv"
    script:
        "../scripts/mlflow_init.py"


rule evaluate:
    input:
        unpack(test_split_files),
        model=MODEL,
        tracking="results/mlflow/initialized.json",
    output:
        errors=f"{ERRORS}.npz",
        run=f"{ERRORS}.run.json",
    params:
        context=evaluation_context(),
    conda:
        "../../envs/transdyn.yaml"
    log:
        "results/logs/evaluate/{variant}_{dataset}_{method}_p{p}_h{h}_{avg}.log",
    benchmark:
        "results/benchmarks/evaluate/{variant}_{dataset}_{method}_p{p}_h{h}_{avg}.tsv"
    script:
        "../scripts/evaluate.py"


rule aggregate:
    input:
        errors=errors_files(),
        runs=errors_files(".run.json"),
    output:
        [
            report(f, caption="../report/figure4.rst", category="Results")
            for f in report_outputs()["figure4"].values()
        ],
        [
            report(f, caption="../report/figure5.rst", category="Results")
            for f in report_outputs()["figure5"].values()
        ],
        report_targets()[2 * len(config["benchmark"]["datasets"]) :],
    params:
        outputs=report_outputs(),
        config=config,
    conda:
        "../../envs/transdyn.yaml"
    log:
        "results/logs/aggregate/aggregate.log",
    benchmark:
        "results/benchmarks/aggregate/aggregate.tsv"
    script:
        "../scripts/aggregate.py"
