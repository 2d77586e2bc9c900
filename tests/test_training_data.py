"""The learners' data path: cached / per-batch standardized batches, CPU threads."""

import os
import subprocess
import sys

import numpy as np
import torch

from transdyn.methods._torch import BatchSource
from transdyn.data.windows import Windows, compute_standardization


def test_cached_batches_equal_per_batch_gathering_and_the_float64_path(small_splits):
    train = Windows(*small_splits["real"]["training"], 10, 2, False)
    stats = compute_standardization(train)
    cached = BatchSource(train, stats, torch.device("cpu"), cache_mb=64)
    direct = BatchSource(train, stats, torch.device("cpu"), cache_mb=0)
    assert cached.cached is not None and direct.cached is None
    rows = np.random.default_rng(0).choice(train.n, 700, replace=False)
    (xc, zc), (xd, zd) = cached.batch(rows), direct.batch(rows)
    assert xc.dtype == torch.float32 and xc.shape == (700, train.input_dim) and zc.shape == (700, 9)
    assert torch.equal(xc, xd) and torch.equal(zc, zd)
    exact = stats.scale_inputs(train.inputs(rows))
    np.testing.assert_allclose(xc.numpy(), exact, rtol=1e-5, atol=1e-5)
    change = stats.scale_change(train.targets(rows) - train.current(rows))
    np.testing.assert_allclose(zc.numpy(), change, rtol=1e-6, atol=1e-6)


def test_cache_limit_is_respected(small_splits):
    train = Windows(*small_splits["real"]["training"], 100, 1, False)
    size_mb = train.n * (train.input_dim + 9) * 4 / 2**20
    stats = compute_standardization(train)
    assert BatchSource(train, stats, torch.device("cpu"), cache_mb=size_mb * 0.99).cached is None
    assert BatchSource(train, stats, torch.device("cpu"), cache_mb=size_mb * 1.01).cached is not None


def test_a_job_limits_its_threads_before_any_numerical_import_and_resizes_what_had_loaded():
    """run_job's module imports no numerical library, so the variables
    limit_threads sets come first; a library already loaded is resized
    (threadpoolctl), not left at every core."""
    code = ("import sys; import transdyn.stages; "
            "print(sorted(m for m in ('numpy', 'scipy', 'torch', 'tensorflow') if m in sys.modules)); "
            "import numpy; from threadpoolctl import threadpool_info; "
            "from transdyn.core.threads import limit_threads; limit_threads(1); "
            "print(sorted({pool['num_threads'] for pool in threadpool_info()}))")
    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    lines = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                           check=True).stdout.split("\n")
    assert lines[0] == "[]" and lines[1] == "[1]"


def test_limit_threads_holds_torch_to_the_jobs_cpus():
    code = ("from transdyn.core.threads import limit_threads; limit_threads(1); "
            "import torch; print(torch.get_num_threads())")
    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert out.stdout.strip() == "1"
    env["OMP_NUM_THREADS"] = "2"   # the user's setting wins
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert out.stdout.strip() == "2"
