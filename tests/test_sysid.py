"""System identification: exact on the twin, consistent constraints, I/O."""

import numpy as np
import pytest

from transdyn.methods import Method
from transdyn.methods.sysid import SysIdCAD, SysIdLMI, SysIdLS, pseudo_inertias
from transdyn.data.windows import Windows, compute_standardization

# Strided evaluation windows keep the file fast: forward integration costs
# one batched dynamics call per step, and the windows overlap heavily anyway.
TEST_STRIDE = 5
VALIDATION_STRIDE = 10


def _windows(small_splits, variant, split, p=10, h=1, avg=False):
    obs, act = small_splits[variant][split]
    if split == "training":
        return Windows(obs, act, p, h, avg)
    stride = VALIDATION_STRIDE if split == "validation" else TEST_STRIDE
    starts = "shared" if split.startswith("test") else "all"
    return Windows(obs, act, p, h, avg, starts=starts, stride=stride)


def _fit(model, small_splits, variant, p=10):
    train = _windows(small_splits, variant, "training", p)
    return model.fit(train, _windows(small_splits, variant, "validation", p), compute_standardization(train))


def _angle_errors(model, test):
    """Absolute angle errors (n, 3) of a model and of the no-change baseline."""
    rows = np.arange(test.n)
    target = test.targets(rows)[:, :3]
    return np.abs(model.predict_windows(test)[:, :3] - target), np.abs(test.current(rows)[:, :3] - target)


@pytest.fixture(scope="module")
def fitted(small_splits):
    """{(variant, name): model fitted at p = 10}; the twin's friction for CAD on sim."""
    models = {}
    for variant in ("sim", "real"):
        cad = SysIdCAD(viscous_friction=0.01 if variant == "sim" else 0.0)
        for name, model in (("cad", cad), ("ls", SysIdLS()), ("lmi", SysIdLMI())):
            models[variant, name] = _fit(model, small_splits, variant)
    return models


@pytest.mark.parametrize("p", [1, 10])
def test_cad_is_the_twin(small_splits, p):
    # the twin is CAD + viscous 0.01 integrated exactly as sysid predicts
    model = _fit(SysIdCAD(viscous_friction=0.01), small_splits, "sim", p)
    error, baseline = _angle_errors(model, _windows(small_splits, "sim", "test_iid", p))
    assert error.max() < 1e-9, error.max()
    assert baseline.mean() > 1e-4  # the check is not vacuous


@pytest.mark.parametrize("name", ["ls", "lmi"])
def test_identified_model_recovers_the_twin(fitted, small_splits, name):
    error, baseline = _angle_errors(fitted["sim", name], _windows(small_splits, "sim", "test_iid"))
    assert error.mean() * 100 < baseline.mean(), (error.mean(), baseline.mean())


@pytest.mark.parametrize("variant", ["sim", "real"])
def test_lmi_solution_is_physically_consistent(fitted, variant):
    theta = fitted[variant, "lmi"].theta_
    eigenvalues = np.linalg.eigvalsh(pseudo_inertias(theta))
    assert eigenvalues.min() >= -1e-7, eigenvalues.min(axis=1)
    masses = theta[[0, 10, 20]]
    assert np.all(masses >= 0.01 - 1e-6) and np.all(masses <= 0.5 + 1e-6), masses
    assert np.all(theta[30:] >= -1e-8), theta[30:]


def test_real_is_much_harder_than_sim(fitted, small_splits, record_property):
    errors = {}
    for variant in ("sim", "real"):
        test = _windows(small_splits, variant, "test_iid")
        for name in ("cad", "ls", "lmi"):
            error, baseline = _angle_errors(fitted[variant, name], test)
            errors[variant, name] = float(error.mean())
            record_property(f"angle_mae_p10_{variant}_{name}", errors[variant, name])
        record_property(f"angle_mae_p10_{variant}_no_change", float(baseline.mean()))
    print({f"{v}/{n}": f"{e:.3g}" for (v, n), e in errors.items()})
    # Measured (small_splits, p = 10, test_iid, stride 5): angle MAE 4.3e-7 (ls) and
    # 5.0e-7 (lmi) rad on sim, 1.17e-3 rad for both on real: ~2300-2700x. The
    # bound asks for 100x, a >20x margin for data or solver changes; the twin's
    # own CAD model is exact on sim (0) and worst on real (2.2e-2, above ls).
    for name in ("ls", "lmi"):
        assert errors["real", name] > 100 * errors["sim", name], errors
    assert errors["sim", "cad"] < 1e-9 and errors["real", "cad"] > errors["real", "ls"], errors


@pytest.mark.parametrize("name", ["cad", "ls", "lmi"])
def test_save_load_predicts_identically(fitted, small_splits, tmp_path, name):
    model = fitted["real", name]
    test = _windows(small_splits, "real", "test_iid")
    model.save(tmp_path / name)
    loaded = Method.load(tmp_path / name)
    assert type(loaded) is type(model) and loaded.hyperparameters == model.hyperparameters
    assert np.array_equal(loaded.predict_windows(test), model.predict_windows(test))


def test_vectorized_prediction_equals_per_window_loop(fitted, small_splits):
    # the real-data fit has Coulomb terms and non-CAD inertias: a full workout
    model = fitted["real", "lmi"]
    test = _windows(small_splits, "real", "test_iid")
    rows = np.linspace(0, test.n - 1, 7).astype(int)
    inputs, current = test.inputs(rows), test.current(rows)
    batch = model.predict(inputs, current)
    loop = np.concatenate([model.predict(inputs[i:i + 1], current[i:i + 1]) for i in range(rows.size)])
    np.testing.assert_allclose(batch, loop, rtol=1e-12, atol=1e-12)
    # the torque channel is the last applied torque u_{t+p-1}
    # the torque channel is the last applied torque u_{t+p-1}, read here straight from the actions
    rollout, t = test.index[rows, 0], test.index[rows, 1]
    last_torque = np.stack([test.actions[r, s + test.horizon - 1] for r, s in zip(rollout, t)])
    np.testing.assert_array_equal(batch[:, 6:], last_torque)


@pytest.mark.parametrize("p,h,avg", [(10, 10, False), (10, 1, True), (1000, 1, False)])
@pytest.mark.parametrize("cls", [SysIdCAD, SysIdLS, SysIdLMI])
def test_unsupported_settings_are_refused(small_splits, cls, p, h, avg):
    obs, act = small_splits["sim"]["training"]
    windows = Windows(obs, act, p, h, avg)
    with pytest.raises(ValueError, match="does not support"):
        cls().fit(windows, windows, compute_standardization(windows))


def test_bad_hyperparameters_are_refused():
    with pytest.raises(ValueError, match="solver"):
        SysIdLMI(solver="MOSEK")
    with pytest.raises(TypeError):
        SysIdLS(ridge=1.0)  # a typo in a config must not pass silently


def test_armature_columns_recover_the_rotor_inertia():
    """On an emulator whose only effect is the rotor inertia (exact actuation,
    exact sensing), the rigid-body model cannot express it; with three armature
    columns it predicts exactly. Only the tip joint's armature is identifiable
    alone: a rotor inertia on joint 1 (2) acts like more inertia of link 1 (2)
    about its own axis, so the least-squares split between the two follows
    the regularization towards CAD, not the truth."""
    from transdyn.experiments import ablation
    from transdyn.data import emulator, recordings, splits

    from test_emulator import small_config

    config = ablation.configured(small_config(1200), set())   # every effect off
    config["emulator"]["effects"]["rotor_inertia"] = {"inertia": [1.0e-3, 2.0e-3, 0.5e-3]}
    arrays, _ = emulator.record("Sines", config)
    data = {name: recordings.observations_actions(split)
            for name, split in splits.split_recording(arrays, config["layout"]).items()}
    errors = {}
    for armature in (False, True):
        model = _fit(SysIdLS(smoothing_sigma=0.0, armature=armature), {"real": data}, "real", p=1)
        errors[armature] = _angle_errors(model, _windows({"real": data}, "real", "test_iid", p=1))[0].mean()
    # measured: 1.3e-15 rad with the columns, 7.6e-6 rad without
    assert errors[True] < 1e-12 and errors[False] > 1e4 * errors[True], errors
    np.testing.assert_allclose(model.theta_[38], 0.5e-3, rtol=1e-6)
