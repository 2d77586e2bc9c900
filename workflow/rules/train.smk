# Stage 5: one rule per method (train_<method>), one job per
# (variant, dataset, training block, p, h, averaging) cell that the method supports.

for _method in config["methods"]:

    rule:
        name:
            rule_name(_method)
        input:
            unpack(training_inputs_of(_method)),
        output:
            model=directory(MODEL.replace("{method}", _method)),
        priority: train_priority_of(_method)
        params:
            hyperparameters=config["methods"][_method]["hyperparameters"],
            training_options=config["training"],
        threads: 1
        resources:
            mem_mb=mem_mb_of(rule_name(_method)),
        conda:
            "../../envs/transdyn.yaml"
        log:
            f"{R}/logs/{rule_name(_method)}/{JOB}.log",
        benchmark:
            f"{R}/benchmarks/{rule_name(_method)}/{JOB}.tsv"
        script:
            "../scripts/stage.py"
