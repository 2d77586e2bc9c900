# Input functions, wildcard constraints, the config's validation beyond its schema and the store check (the MLflow store at the start of a run).
from snakemake.logging import logger

from transdyn.core.config import report_config, train_blocks
from transdyn.methods import inherit
from transdyn.plan import model_keys, recursive_horizons, reused_model, scored_keys, train_priority, unheld, validate
from transdyn.core.grid import CELL, DATASETS, VARIANTS, ModelKey, cells, experiment_name, results_name, role_blocks
from transdyn.data.splits import SPLITS, rotation_splits, test_split, training_split, validation_split
from transdyn.core import paths
from transdyn.data.recordings import metadata_path
from transdyn.data.fingerprint import recording_digest
from transdyn.reporting import outputs
from transdyn.tracking import reference as references
from transdyn.tracking.store_check import check_store

config["methods"] = inherit(config["methods"])   # nn-ensemble: nn's hyper-parameters, given once
validate(config)


def repository_path(path):
    """A config path relative to the repository (absolute paths as they are)."""
    return path if os.path.isabs(path) else os.path.join(workflow.basedir, path)


def open_reference():
    """The reference the config ranks against (config key reference), checked
    against this run's protocol and digests before any job; None without one."""
    if not config.get("reference"):
        return None
    held = references.load(repository_path(config["reference"]))
    if workflow.is_main_process:   # once per run: a local copy's digest hashes its files
        references.check_config(held, config)
    return held


# Its methods' rows are read from it: none of their models is trained or evaluated here.
REFERENCE = open_reference()

# Every output lives under R: results of different data (emulator, the real
# release, a local copy) never share a tree, so they can never mix.
R = f"results/{results_name(config)}"
# The blocks models are trained on in turn (benchmark.train_blocks); each
# one's models, errors and normalization live under b{block}.
TRAIN_BLOCKS = train_blocks(config)
ALL_SPLITS = SPLITS + rotation_splits(TRAIN_BLOCKS)


# core.paths.WILDCARDS (what paths.parse reads back), narrowed to this run's
# splits and methods
wildcard_constraints:
    **{**paths.WILDCARDS, "split": "|".join(ALL_SPLITS), "method": "|".join(config["methods"])},


DATA_CONFIG_SECTIONS = ("data", "layout", "emulator", "safety", "controllers")


def data_params(wildcards=None):
    """The config sections a recording depends on, passed as params so that
    editing any of them reruns exactly the data stages."""
    return {key: config[key] for key in DATA_CONFIG_SECTIONS}


# The path templates of transdyn.core.paths below R; braces are wildcards.
RECORDING = paths.under(R, paths.RECORDING)
SPLIT = paths.under(R, paths.SPLIT)
NORMALIZATION = paths.under(R, paths.NORMALIZATION)
MODEL = paths.under(R, paths.MODEL)
ERRORS = paths.under(R, paths.ERRORS)
SHIFT = paths.under(R, paths.SHIFT)
MANIFEST = paths.under(R, paths.MANIFEST)
fill = paths.fill


def sidecar(recording):
    """The JSON sidecar of a recording path."""
    return str(metadata_path(recording))


def full_recordings():
    return expand(RECORDING, variant=VARIANTS, dataset=config["data"]["datasets"])


def split_files():
    return expand(SPLIT, variant=VARIANTS, dataset=config["data"]["datasets"], split=ALL_SPLITS)


def grid_cells():
    """Every (variant, dataset, block, p, h, avg) of the benchmark grid, as wildcards."""
    bench = config["benchmark"]
    return [dict(variant=v, dataset=d, block=b, **cell.wildcards)
            for v in bench["variants"] for d in bench["datasets"] for b in TRAIN_BLOCKS
            for cell in cells(bench)]


def normalization_files():
    return [NORMALIZATION.format(**wildcards) for wildcards in grid_cells()]


def normalization_cells():
    """[p, h, avg] of every grid cell: one job per (variant, dataset, block)
    computes them all from one load of the block's training split."""
    return [[cell.p, cell.h, cell.wildcards["avg"]] for cell in cells(config["benchmark"])]


def normalization_outputs():
    """The normalization file of every cell of one (variant, dataset, block), wildcards left in braces."""
    return [fill(NORMALIZATION, **cell.wildcards) for cell in cells(config["benchmark"])]


def data_figures():
    """Figure 2 and the twin overlay, of Sines only (the paper's Figure 2 shows its controllers)."""
    if "Sines" not in config["data"]["datasets"]:
        return []
    return [path for output in outputs.of_rule("data_figures") for path in output.file_list(R, ["Sines"])]


def data_targets():
    return full_recordings() + split_files() + normalization_files() + data_figures() + [MANIFEST]


# a model's name in log and benchmark files
JOB = f"{{variant}}_{{dataset}}_b{{block}}_{CELL}"


def rule_name(method):
    """train_<method>, with "-" as "_" since names must be identifiers: train_sysid_ls."""
    return f"train_{method.replace('-', '_')}"


# Every job runs on one thread (rules' threads: 1; --set-threads or Slurm's
# cpus_per_task give it more, and transdyn.core.threads holds numpy, torch and
# TensorFlow to it) and declares the memory it peaks at, so that
# `snakemake -j2 --resources mem_mb=N` keeps the jobs running at once within N.
# The peaks are the largest max_rss of each rule's benchmark files in the
# fresh-clone default run of 957985c on the emulator (2 cores), with a third to
# spare (bench/bench_memory.py's suggestion); split_block, which the default does
# not run, is an estimate.
MEM_MB = {
    "acquire": 1200, "twin": 1100, "split": 800, "split_block": 800, "normalize": 400, "data_figures": 1200,
    "manifest": 200, "train_linear": 1400, "train_linear_sgd": 900, "train_nn": 1800, "train_nn_ensemble": 1900,
    "train_svgp": 2200, "train_eql": 700, "train_sysid_cad": 300, "train_sysid_ls": 400, "train_sysid_lmi": 400,
    "evaluate": 1000, "rollout": 700, "shift": 800, "track": 400, "aggregate": 600,
}
#: a rule MEM_MB does not list (a method a user added)
DEFAULT_MEM_MB = 2000


def mem_mb_of(rule):
    """The resources.mem_mb rule `rule` declares (MEM_MB)."""
    return MEM_MB.get(rule, DEFAULT_MEM_MB)


def train_key(method, wildcards):
    """The key of a train_<method> job's model (its rule fixes the method, the wildcards give the rest)."""
    return ModelKey.from_wildcards({**dict(wildcards.items()), "method": method})


def train_priority_of(method):
    """The priority function of train_<method>'s jobs: longest first (plan.train_priority)."""

    def priority(wildcards):
        return train_priority(config, train_key(method, wildcards))

    return priority


def model_dirs(method=None):
    """Model directories of every (method, cell) the protocol allows, but the reference's."""
    return [MODEL.format(**key.wildcards) for key in unheld(model_keys(config, method), REFERENCE)]


def split_path(wildcards, split):
    return fill(SPLIT, variant=wildcards.variant, dataset=wildcards.dataset, split=split)


def cell_training_inputs(cell):
    """The training block's training and validation splits and the cell's
    normalization; cell: {variant, dataset, block, p, h, avg}."""
    block = int(cell["block"])
    return {
        "training": fill(SPLIT, variant=cell["variant"], dataset=cell["dataset"], split=training_split(block)),
        "validation": fill(SPLIT, variant=cell["variant"], dataset=cell["dataset"], split=validation_split(block)),
        "normalization": fill(NORMALIZATION, **cell),
    }


def training_inputs(wildcards):
    return cell_training_inputs(dict(wildcards.items()))


def training_inputs_of(method):
    """The input function of train_<method>: the cell's splits and
    normalization, and the model whose fit it takes over where there is one
    (reuse: nn-ensemble's member 0, plan.reused_model)."""

    def inputs(wildcards):
        found = training_inputs(wildcards)
        reused = reused_model(config, train_key(method, wildcards))
        if reused:
            found["reuse"] = MODEL.format(**reused.wildcards)
        return found

    return inputs


def training_split_file(wildcards):
    return split_path(wildcards, training_split(int(wildcards.block)))


def errors_files(suffix=".npz"):
    """Errors file (or its MLflow run record, suffix .record.json) of every
    model and of every one-step model's recursive rollouts this run scores."""
    return [ERRORS.format(**key.wildcards) + suffix for key in scored_keys(config, REFERENCE)]


def records_by_key():
    """{run key: its record} of every model and rollout (errors_files' records)."""
    return {key.path: ERRORS.format(**key.wildcards) + ".record.json" for key in scored_keys(config, REFERENCE)}


def reference_file():
    """[the reference file] where the run ranks against one, else []."""
    return [str(REFERENCE.path)] if REFERENCE else []


# a one-step model's rollouts to every recursive horizon P, one job: errors
# (and records) under method rec-<method>, one file per P
ROLLOUT_JOB = "{variant}_{dataset}_b{block}_h{h}_{avg}"


def rollout_outputs(suffix):
    return [fill(ERRORS, method="rec-{method}", p=horizon) + suffix for horizon in recursive_horizons(config)]


def one_step_model(wildcards):
    """The p = 1 model a rollout feeds its own predictions."""
    return MODEL.format(**{**dict(wildcards.items()), "p": 1})


def one_step_training_inputs(wildcards):
    """training_inputs of the one-step model (its run names the data it saw)."""
    return cell_training_inputs({**dict(wildcards.items()), "p": "1"})


def test_blocks(wildcards):
    """{test role: block} for the training block: test_iid is its own block's
    test rollouts, test_transfer_k block k's."""
    return role_blocks(int(wildcards.block), config["layout"]["n_blocks"])


def test_split_files(wildcards):
    """{test role: the split file of the block that plays it}."""
    return {role: split_path(wildcards, test_split(b)) for role, b in test_blocks(wildcards).items()}


# runs.json, track's output. A target itself, not only aggregate's input: a
# forced track that is killed leaves it missing beside aggregate's complete
# outputs, and Snakemake does not rerun a job for a missing intermediate file.
RUNS = paths.under(R, paths.RUNS)
# Written by the store check below when the store lacks what runs.json and
# report_run.json say it holds; newer than runs.json, it reruns track.
STORE_CHECK = paths.under(R, paths.STORE_CHECK)


def store_check_input(wildcards):
    """[STORE_CHECK] once the store check has written it, else []."""
    return [STORE_CHECK] if os.path.exists(STORE_CHECK) else []


def shift_files():
    bench = config["benchmark"]
    return expand(SHIFT, variant=bench["variants"], dataset=bench["datasets"], block=TRAIN_BLOCKS)


def evaluation_context():
    return {
        "budget": config["budget"],
        "data_source": config["data"]["source"],
        "results_name": results_name(config),
        "stride": config["evaluation"]["stride"],
        "metrics": config["evaluation"]["metrics"],
        "seeds": {"training": config["training"]["seed"], "emulator": config["emulator"]["seed"]},
    }


def convergence_check():
    """[the convergence check the report's table reads] (report.convergence_check,
    relative to the repository), or [] when the config names none."""
    path = config["report"].get("convergence_check")
    return [repository_path(path)] if path else []


def report_outputs():
    """{key: path or {dataset: path}} of every aggregate output (transdyn.reporting.outputs)."""
    return outputs.paths(R, config["benchmark"]["datasets"])


def declared(key):
    """One declared output as a rule's output, {dataset} left a wildcard, in Snakemake's report."""
    output = outputs.BY_KEY[key]
    return report(f"{R}/{output.path}", caption=f"../report/{output.caption}", category=output.category)


def reported(rule):
    """The rule's declared outputs, each in Snakemake's report where it has a category."""
    files = []
    for output in outputs.of_rule(rule):
        for path in output.file_list(R, config["benchmark"]["datasets"]):
            files.append(report(path, caption=f"../report/{output.caption}", category=output.category)
                         if output.category else path)
    return files


def report_captions():
    """{output key: caption text} (a param: editing a caption reruns aggregate)."""
    return outputs.captions(workflow.basedir)


def report_targets():
    """Every aggregate output, and runs.json."""
    return [str(path) for path in reported("aggregate")] + [RUNS]


# Once per run, in the main process only (Slurm jobs parse this file too):
# reads the sqlite store with sqlite3, imports no MLflow.
if workflow.is_main_process:
    _store_problem = check_store(
        config["tracking"],
        records_by_key(),
        [experiment_name(results_name(config), d) for d in config["benchmark"]["datasets"]],
        config["benchmark"]["datasets"],
        RUNS,
        report_outputs()["run"],
        STORE_CHECK,
    )
    if _store_problem:
        logger.warning(_store_problem)
