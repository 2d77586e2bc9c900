"""The recording contract: what load_recording accepts and refuses, and save_recording's output."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from transdyn.data import acquire as acq
from transdyn.core.layout import expected_rollouts
from transdyn.data import recordings as rec

# 4 blocks x (1 test + 0 validation + 1 training) = 8 rollouts of 50 steps.
LAYOUT = {"n_blocks": 4, "n_test": 1, "n_validation": 0, "n_training": 1, "n_prefix": 10}
S, T = 8, 50


def make_arrays(n_rollouts: int = S, n_steps: int = T, seed: int = 0) -> dict[str, np.ndarray]:
    """Release-format channels filled with distinct random values (float64, (S, T, 3))."""
    rng = np.random.default_rng(seed)
    return {key: rng.normal(size=(n_rollouts, n_steps, 3)) for key in rec.CHANNELS}


def write_raw(path, arrays, **savez_kwargs):
    """Write arrays with plain np.savez, bypassing the checks (to build bad files)."""
    with open(path, "wb") as handle:
        np.savez(handle, **arrays, **savez_kwargs)
    return path


# --- building bad files: each returns the path it wrote ---------------------------------


def _missing_key(path):
    arrays = make_arrays()
    del arrays["desired_torques"]
    return write_raw(path, arrays)


def _wrong_last_dim(path):
    arrays = make_arrays()
    arrays["measured_torques"] = arrays["measured_torques"][..., :2].copy()
    return write_raw(path, arrays)


def _wrong_rank(path):
    arrays = make_arrays()
    arrays["measured_angles"] = arrays["measured_angles"][:, :, 0].copy()
    return write_raw(path, arrays)


def _inconsistent(path):
    arrays = make_arrays()
    arrays["measured_velocities"] = arrays["measured_velocities"][:, :40].copy()
    return write_raw(path, arrays)


def _non_finite(path):
    arrays = make_arrays()
    arrays["constrained_torques"][1, 3, 2] = np.nan
    arrays["constrained_torques"][5, 0, 0] = np.nan
    arrays["constrained_torques"][6, 1, 1] = np.inf
    return write_raw(path, arrays)


def _float32(path):
    arrays = make_arrays()
    arrays["measured_velocities"] = arrays["measured_velocities"].astype(np.float32)
    return write_raw(path, arrays)


def _truncated(path):
    write_raw(path, make_arrays())
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return path


def _corrupted_member(path):
    # Same size, flipped bytes inside the first member's data: only the CRC can tell.
    write_raw(path, make_arrays())
    data = bytearray(path.read_bytes())
    middle = 600
    data[middle : middle + 16] = bytes(b ^ 0xFF for b in data[middle : middle + 16])
    path.write_bytes(bytes(data))
    return path


def _not_a_zip(path):
    path.write_text("this is not an npz\n")
    return path


def _pickled(path):
    arrays = make_arrays()
    objects = np.empty((S, T, 3), dtype=object)
    objects[...] = 0.0
    arrays["measured_angles"] = objects
    return write_raw(path, arrays, allow_pickle=True)


def _too_few_rollouts(path):
    return write_raw(path, make_arrays(n_rollouts=6))


def _too_few_steps(path):
    return write_raw(path, make_arrays(n_steps=LAYOUT["n_prefix"]))


BAD_FILES = {
    "missing key": (_missing_key, ["'desired_torques'", "missing"]),
    "wrong last dim": (
        _wrong_last_dim,
        [
            "'measured_torques'",
            "expected shape (S, T, 3) = (8, 50, 3) like 'measured_angles'",
            "got (8, 50, 2)",
        ],
    ),
    "wrong rank": (_wrong_rank, ["'measured_angles'", "expected shape (S, T, 3), got (8, 50)"]),
    "inconsistent shapes": (
        _inconsistent,
        ["'measured_velocities'", "like 'measured_angles'", "got (8, 40, 3)"],
    ),
    "nan and inf": (
        _non_finite,
        ["'constrained_torques'", "2 NaN and 1 inf", "first at index (s, t, j) = (1, 3, 2)"],
    ),
    "float32": (_float32, ["'measured_velocities'", "expected dtype float64, got float32"]),
    "truncated zip": (_truncated, ["not an npz (zip) archive, or a truncated one"]),
    "corrupted member": (_corrupted_member, ["'measured_angles'", "unreadable member"]),
    "not a zip": (_not_a_zip, ["not an npz (zip) archive"]),
    "pickled object array": (_pickled, ["'measured_angles'", "holds a pickled object array, refused"]),
    "wrong number of rollouts": (
        _too_few_rollouts,
        ["'measured_angles'", "expected S = 8 rollouts", "n_blocks x block size", "got 6"],
    ),
    "too few steps": (_too_few_steps, ["'measured_angles'", "T = 10 steps", "at least 11"]),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_load_refuses_bad_file(tmp_path, case):
    build, expected = BAD_FILES[case]
    path = build(tmp_path / "Sines_full.npz")
    with pytest.raises(rec.RecordingError) as caught:
        rec.load_recording(path, n_rollouts=expected_rollouts(LAYOUT), min_steps=LAYOUT["n_prefix"] + 1)
    message = str(caught.value)
    assert message.startswith("Sines_full.npz: ")
    assert "\n" not in message
    for part in expected:
        assert part in message


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_copy_local_refuses_bad_file_and_writes_nothing(tmp_path, case):
    build, expected = BAD_FILES[case]
    source = tmp_path / "release"
    source.mkdir()
    build(source / "Sines_full.npz")
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(rec.RecordingError) as caught:
        acq.copy_local(source, "Sines", out / "Sines_full.npz", LAYOUT)
    for part in ["Sines_full.npz", *expected]:
        assert part in str(caught.value)
    assert list(out.iterdir()) == []  # neither the npz, its sidecar nor a temp file


@pytest.mark.parametrize("case", ["missing key", "nan and inf", "truncated zip", "pickled object array"])
def test_acquire_local_refuses_bad_file_and_writes_nothing(tmp_path, case):
    build, expected = BAD_FILES[case]
    source = tmp_path / "release"
    source.mkdir()
    build(source / "GPs_full.npz")
    config = {"data": {"source": "local", "local_dir": str(source)}, "layout": LAYOUT}
    out = tmp_path / "results" / "data" / "real"
    with pytest.raises(rec.RecordingError) as caught:
        acq.acquire_recording(config, "GPs", out / "GPs_full.npz")
    assert "GPs_full.npz" in str(caught.value)
    for part in expected:
        assert part in str(caught.value)
    assert not out.exists() or list(out.iterdir()) == []


def test_load_accepts_extra_keys(tmp_path):
    arrays = make_arrays()
    path = write_raw(tmp_path / "Sines_full.npz", {**arrays, "notes": np.arange(3)})
    loaded = rec.load_recording(path, n_rollouts=S, min_steps=T)
    assert set(loaded) == set(rec.CHANNELS)


def test_load_missing_file(tmp_path):
    with pytest.raises(rec.RecordingError, match="nothere_full.npz: no such file"):
        rec.load_recording(tmp_path / "nothere_full.npz")


def test_round_trip_exact(tmp_path):
    arrays = make_arrays()
    path = rec.save_recording(tmp_path / "Sines_full.npz", arrays)
    loaded = rec.load_recording(path, n_rollouts=S, min_steps=T)
    assert list(loaded) == list(rec.CHANNELS)
    for key in rec.CHANNELS:
        assert loaded[key].dtype == np.float64
        np.testing.assert_array_equal(loaded[key], arrays[key])
        assert loaded[key].tobytes() == arrays[key].tobytes()


def test_save_writes_exactly_the_release_keys(tmp_path):
    arrays = {**make_arrays(), "seed": np.arange(4)}
    path = rec.save_recording(tmp_path / "Sines_full.npz", arrays)
    with np.load(path, allow_pickle=False) as npz:
        assert sorted(npz.files) == sorted(rec.CHANNELS)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["Sines_full.npz"]


def test_save_is_deterministic(tmp_path):
    arrays = make_arrays()
    first = rec.save_recording(tmp_path / "a_full.npz", arrays, {"seed": 1}).read_bytes()
    second = rec.save_recording(tmp_path / "b_full.npz", arrays, {"seed": 1}).read_bytes()
    assert first == second
    assert (tmp_path / "a_full.meta.json").read_bytes() == (tmp_path / "b_full.meta.json").read_bytes()


def test_metadata_sidecar(tmp_path):
    meta = {"source": "emulator", "seed": np.int64(20200601), "scale": np.array([1.0, 2.0])}
    path = rec.save_recording(tmp_path / "Sines_full.npz", make_arrays(), meta)
    sidecar = tmp_path / "Sines_full.meta.json"
    assert rec.metadata_path(path) == sidecar
    expected = {"source": "emulator", "seed": 20200601, "scale": [1.0, 2.0],
                "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}
    assert json.loads(sidecar.read_text()) == expected
    assert rec.load_metadata(path) == expected


def test_sidecar_sha256_is_of_the_written_file_and_replaces_a_given_one(tmp_path):
    path = rec.save_recording(tmp_path / "Sines_full.npz", make_arrays(), {"sha256": "forged", "run": 1})
    assert rec.load_metadata(path) == {"run": 1, "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}
    assert rec.load_metadata(path)["sha256"] == rec.sha256_of(path)


def test_load_metadata_without_sidecar(tmp_path):
    path = rec.save_recording(tmp_path / "Sines_full.npz", make_arrays())
    assert rec.load_metadata(path) == {}


def test_save_without_metadata_removes_stale_sidecar(tmp_path):
    path = rec.save_recording(tmp_path / "Sines_full.npz", make_arrays(), {"run": 1})
    rec.save_recording(path, make_arrays(seed=1))
    assert rec.load_metadata(path) == {}


@pytest.mark.parametrize("case", ["missing key", "nan and inf", "float32", "inconsistent shapes"])
def test_save_refuses_bad_arrays_and_writes_nothing(tmp_path, case):
    build, expected = BAD_FILES[case]
    # Build the bad file, read its arrays back raw, and hand them to save_recording.
    raw = tmp_path / "raw"
    raw.mkdir()
    with np.load(build(raw / "x.npz"), allow_pickle=False) as npz:
        arrays = {key: npz[key] for key in npz.files}
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(rec.RecordingError) as caught:
        rec.save_recording(out / "Sines_full.npz", arrays, {"source": "test"})
    assert str(caught.value).startswith("Sines_full.npz: ")
    for part in expected:
        assert part in str(caught.value)
    assert list(out.iterdir()) == []


def test_save_refuses_unserialisable_metadata_and_writes_nothing(tmp_path):
    with pytest.raises(TypeError, match="not JSON serializable"):
        rec.save_recording(tmp_path / "Sines_full.npz", make_arrays(), {"bad": object()})
    assert list(tmp_path.iterdir()) == []


def test_save_keeps_old_file_when_refusing(tmp_path):
    path = rec.save_recording(tmp_path / "Sines_full.npz", make_arrays(), {"run": 1})
    before = path.read_bytes()
    bad = make_arrays()
    bad["measured_angles"][0, 0, 0] = np.inf
    with pytest.raises(rec.RecordingError):
        rec.save_recording(path, bad, {"run": 2})
    assert path.read_bytes() == before
    assert rec.load_metadata(path) == {"run": 1, "sha256": hashlib.sha256(before).hexdigest()}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["Sines_full.meta.json", "Sines_full.npz"]


def test_observations_actions_shapes_and_order():
    arrays = make_arrays()
    obs, act = rec.observations_actions(arrays)
    assert obs.shape == (S, T, 9)
    assert act.shape == (S, T, 3)
    np.testing.assert_array_equal(obs[..., 0:3], arrays["measured_angles"])
    np.testing.assert_array_equal(obs[..., 3:6], arrays["measured_velocities"])
    np.testing.assert_array_equal(obs[..., 6:9], arrays["measured_torques"])
    np.testing.assert_array_equal(act, arrays["constrained_torques"])


def test_expected_rollouts():
    assert expected_rollouts(LAYOUT) == 8
    assert expected_rollouts({"n_blocks": 4, "n_test": 9, "n_validation": 3, "n_training": 38}) == 200
