"""Hostile and broken recordings, each crafted for real (zipfile and numpy's .npy
header writers) and refused with a one-line RecordingError, or handled:

* too large: a header declaring 200 x 10^7 x 3 float64 per channel, a zip bomb
  (a small compressed member declaring gigabytes), refused before any array is
  allocated, against ``data.max_bytes`` (a small bound in a test, and the real
  default 4 GB);
* forged headers: declaring more or fewer bytes than the member holds, negative
  dimensions, an unknown .npy version, a member that is no .npy at all;
* dtypes: big-endian float64 (handled: native float64 returned), int64, float32,
  float16, complex, structured, and pickled object arrays (refused, never unpickled);
* layout: Fortran order (handled: C order returned), zero rollouts or steps (refused);
* extra members (the release's ``index``, junk): ignored, never read;
* the bound as wired from the config: acquire (local, edmond) and the release's files.
"""

from __future__ import annotations

import io
import time
import tracemalloc
import zipfile
from pathlib import Path

import numpy as np
import pytest

from transdyn.data import acquire as acq
from transdyn.data import recordings as rec
from transdyn.data import release

LAYOUT = {"n_blocks": 4, "n_test": 1, "n_validation": 0, "n_training": 1, "n_prefix": 10}
S, T = 8, 50
HUGE = (200, 10**7, 3)  # 48 GB of float64 per channel
NAME = "Sines_full.npz"


def channels(n_rollouts=S, n_steps=T, seed=0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {key: rng.normal(size=(n_rollouts, n_steps, 3)) for key in rec.CHANNELS}


def npy(array: np.ndarray) -> bytes:
    """A member's bytes exactly as np.save writes them (header + data, any dtype/order)."""
    buffer = io.BytesIO()
    np.lib.format.write_array(buffer, array, allow_pickle=True)
    return buffer.getvalue()


def header_only(shape, dtype="<f8", fortran_order=False, version=(1, 0), data: bytes = b"") -> bytes:
    """A hand-written .npy header declaring shape and dtype, followed by data (default none)."""
    buffer = io.BytesIO()
    header = {"descr": np.lib.format.dtype_to_descr(np.dtype(dtype)), "fortran_order": fortran_order,
              "shape": tuple(shape)}
    if version == (1, 0):
        np.lib.format.write_array_header_1_0(buffer, header)
    elif version == (2, 0):
        np.lib.format.write_array_header_2_0(buffer, header)
    else:
        np.lib.format._write_array_header(buffer, header, version)
    return buffer.getvalue() + data


def write_zip(path: Path, members: dict[str, bytes], compression=zipfile.ZIP_STORED,
              declare: dict[str, int] | None = None) -> Path:
    """An npz written member by member; declare: member -> forged uncompressed size in
    the zip directory (what a zip bomb claims)."""
    with zipfile.ZipFile(path, "w", compression) as archive:
        for member, data in members.items():
            archive.writestr(member, data)
        for member, size in (declare or {}).items():
            archive.getinfo(member).file_size = size  # written into the central directory on close
    return path


def recording(path: Path, arrays=None, replace: dict[str, bytes] | None = None, extra=None, **kwargs) -> Path:
    """The five channels of arrays (default: channels()) as members, some replaced by raw bytes."""
    arrays = channels() if arrays is None else arrays
    members = {f"{key}.npy": npy(arrays[key]) for key in rec.CHANNELS}
    members.update(replace or {})
    members.update(extra or {})
    return write_zip(path, members, **kwargs)


def refused(path, *parts, kind=rec.RecordingError, **kwargs) -> str:
    """load_recording(path) raises kind with a one-line message naming the file and each part."""
    with pytest.raises(kind) as caught:
        rec.load_recording(path, **kwargs)
    message = str(caught.value)
    assert message.startswith(f"{Path(path).name}: ") and "\n" not in message, message
    for part in parts:
        assert part in message, (part, message)
    return message


def peak_bytes(function) -> tuple[float, int]:
    """(seconds, peak traced allocation in bytes) of function() (which must raise RecordingError)."""
    tracemalloc.start()
    started = time.perf_counter()
    try:
        with pytest.raises(rec.RecordingError):
            function()
        seconds = time.perf_counter() - started
        return seconds, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


# --- too large --------------------------------------------------------------------------


@pytest.mark.parametrize("version", [(1, 0), (2, 0)])
def test_header_declaring_48_gb_per_channel_is_refused_fast_without_allocating(tmp_path, version):
    members = {f"{key}.npy": header_only(HUGE, version=version) for key in rec.CHANNELS}
    path = write_zip(tmp_path / NAME, members)
    assert path.stat().st_size < 10_000
    total = 5 * 200 * 10**7 * 3 * 8
    refused(path, f"arrays of {total} bytes", "data.max_bytes = 4000000000", kind=rec.RecordingTooLarge)
    seconds, peak = peak_bytes(lambda: rec.load_recording(path))
    assert seconds < 1.0
    assert peak < 5_000_000  # nothing near an array's size was allocated (no MemoryError either)


def test_header_total_over_a_small_bound_names_the_size_and_the_key(tmp_path):
    path = recording(tmp_path / NAME)  # a valid file of 5 x 9600 bytes of data
    message = refused(path, "arrays of 48000 bytes", "data.max_bytes = 40000", kind=rec.RecordingTooLarge,
                      max_bytes=40_000)
    assert "refused unread" in message
    assert rec.load_recording(path, max_bytes=48_000)["measured_angles"].shape == (S, T, 3)  # at the bound


def test_zip_bomb_against_a_small_bound(tmp_path):
    """Deflated zeros: 9.6 MB of content per channel in a file of a few tens of kB."""
    zeros = {key: np.zeros((S, 400_000 // S, 3)) for key in rec.CHANNELS}
    path = recording(tmp_path / NAME, zeros, compression=zipfile.ZIP_DEFLATED)
    assert path.stat().st_size < 200_000
    message = refused(path, "key 'measured_angles'", "member declares 9600128 bytes uncompressed",
                      "data.max_bytes = 1000000", kind=rec.RecordingTooLarge, max_bytes=1_000_000)
    assert "compressed)" in message
    seconds, peak = peak_bytes(lambda: rec.load_recording(path, max_bytes=1_000_000))
    assert seconds < 1.0 and peak < 2_000_000  # refused without decompressing
    # The same compressed file, within the bound, is a valid recording.
    loaded = rec.load_recording(path)
    assert all(not loaded[key].any() for key in rec.CHANNELS)


def test_zip_bomb_declaring_5_gb_against_the_default_bound(tmp_path):
    """A member's zip entry declaring 5 GB (zip64) for a 1 kB deflated body."""
    members = {f"{key}.npy": npy(array) for key, array in channels().items()}
    members["measured_torques.npy"] = npy(np.zeros((S, 5000, 3)))
    path = write_zip(tmp_path / NAME, members, zipfile.ZIP_DEFLATED, declare={"measured_torques.npy": 5 * 10**9})
    assert path.stat().st_size < 100_000
    with zipfile.ZipFile(path) as archive:
        assert archive.getinfo("measured_torques.npy").file_size == 5 * 10**9
    refused(path, "key 'measured_torques'", "member declares 5000000000 bytes uncompressed",
            f"data.max_bytes = {rec.DEFAULT_MAX_BYTES}", kind=rec.RecordingTooLarge)
    seconds, peak = peak_bytes(lambda: rec.load_recording(path))
    assert seconds < 1.0 and peak < 2_000_000


# --- forged or broken members -----------------------------------------------------------


def test_header_declaring_more_than_the_member_holds_is_refused_unread(tmp_path):
    """Within the bound but with no data behind it: refused before the array is allocated."""
    path = recording(tmp_path / NAME, replace={"measured_velocities.npy": header_only((S, 10**6, 3))})
    message = refused(path, "key 'measured_velocities'", "truncated or forged", max_bytes=10**9)
    assert "declares float64 (8, 1000000, 3)" in message


def test_member_longer_than_its_header_is_refused(tmp_path):
    """Trailing bytes after the declared data (they would never be CRC-checked)."""
    data = npy(channels()["desired_torques"]) + b"\0" * 64
    path = recording(tmp_path / NAME, replace={"desired_torques.npy": data})
    refused(path, "key 'desired_torques'", "truncated or forged")


def test_negative_dimension_is_refused(tmp_path):
    path = recording(tmp_path / NAME, replace={"measured_angles.npy": header_only((S, -T, 3))})
    refused(path, "key 'measured_angles'", "invalid shape (8, -50, 3)")


def test_unknown_npy_version_is_refused(tmp_path):
    path = recording(tmp_path / NAME, replace={"measured_angles.npy": header_only((S, T, 3), version=(3, 0))})
    refused(path, "key 'measured_angles'", "unsupported .npy format version 3.0")


def test_channel_member_that_is_not_npy_is_refused(tmp_path):
    path = recording(tmp_path / NAME, replace={"constrained_torques.npy": b"#!/bin/sh\necho hello\n"})
    refused(path, "key 'constrained_torques'", "unreadable member", "magic string is not correct")


def test_oversized_header_text_is_refused(tmp_path):
    """A header dict of 100 kB characters (numpy's own limit is 10 000)."""
    header = "{'descr': '<f8', 'fortran_order': False, 'shape': (8, 50, 3), " + " " * 100_000 + "}\n"
    data = np.lib.format.magic(2, 0) + len(header).to_bytes(4, "little") + header.encode("latin1")
    path = recording(tmp_path / NAME, replace={"measured_angles.npy": data})
    refused(path, "key 'measured_angles'", "unreadable member", "Header info length")


# --- dtypes -----------------------------------------------------------------------------


def test_big_endian_float64_is_converted_to_native(tmp_path):
    arrays = channels()
    big = {key: array.astype(">f8") for key, array in arrays.items()}
    path = recording(tmp_path / NAME, big)
    with zipfile.ZipFile(path) as archive, archive.open("measured_angles.npy") as member:
        np.lib.format.read_magic(member)
        assert np.lib.format.read_array_header_1_0(member)[2] == np.dtype(">f8")  # really big-endian
    loaded = rec.load_recording(path, n_rollouts=S, min_steps=T)
    for key in rec.CHANNELS:
        assert loaded[key].dtype == np.float64 and loaded[key].dtype.isnative
        np.testing.assert_array_equal(loaded[key], arrays[key])
        assert loaded[key].tobytes() == arrays[key].tobytes()


def test_fortran_ordered_arrays_come_back_c_contiguous_with_the_same_values(tmp_path):
    arrays = channels()
    path = recording(tmp_path / NAME, {key: np.asfortranarray(array) for key, array in arrays.items()})
    with zipfile.ZipFile(path) as archive, archive.open("measured_torques.npy") as member:
        np.lib.format.read_magic(member)
        assert np.lib.format.read_array_header_1_0(member)[1] is True  # really Fortran order
    loaded = rec.load_recording(path)
    for key in rec.CHANNELS:
        assert loaded[key].flags.c_contiguous and loaded[key].shape == (S, T, 3)
        np.testing.assert_array_equal(loaded[key], arrays[key])


def test_big_endian_fortran_ordered_together(tmp_path):
    arrays = channels()
    odd = {key: np.asfortranarray(array.astype(">f8")) for key, array in arrays.items()}
    loaded = rec.load_recording(recording(tmp_path / NAME, odd))
    for key in rec.CHANNELS:
        assert loaded[key].flags.c_contiguous and loaded[key].dtype.isnative
        np.testing.assert_array_equal(loaded[key], arrays[key])


@pytest.mark.parametrize("dtype", ["int64", "float32", "float16", "complex128", ">i8", "<f16"])
def test_non_float64_dtype_is_refused_naming_it(tmp_path, dtype):
    arrays = channels()
    arrays["measured_velocities"] = np.zeros((S, T, 3), dtype=dtype)
    path = recording(tmp_path / NAME, arrays)
    refused(path, "key 'measured_velocities'", f"expected dtype float64, got {np.dtype(dtype)}")


def test_structured_dtype_is_refused(tmp_path):
    arrays = channels()
    arrays["measured_angles"] = np.zeros((S, T, 3), dtype=[("a", "<f8")])
    refused(recording(tmp_path / NAME, arrays), "key 'measured_angles'", "expected dtype float64, got [('a', '<f8')]")


class _Tripwire:
    """Unpickling this creates the marker file: proof that a loader unpickled it."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return Path.touch, (self.marker,)


def test_pickled_object_array_is_refused_and_never_unpickled(tmp_path):
    marker = tmp_path / "unpickled"
    objects = np.empty((S, T, 3), dtype=object)
    objects[...] = 0.0
    objects[0, 0, 0] = _Tripwire(marker)
    arrays = {**channels(), "measured_angles": objects}
    path = recording(tmp_path / NAME, arrays)
    refused(path, "key 'measured_angles'", "holds a pickled object array, refused")
    assert not marker.exists()
    with np.load(path, allow_pickle=True) as npz:  # the file really is a working pickle
        npz["measured_angles"]
    assert marker.exists()


# --- shapes -----------------------------------------------------------------------------


def test_zero_rollouts_are_refused_naming_the_key(tmp_path):
    path = recording(tmp_path / NAME, channels(n_rollouts=0))
    refused(path, "key 'measured_angles'", "no rollouts", "got (0, 50, 3)")
    with pytest.raises(rec.RecordingError, match=r"key 'measured_angles': no rollouts"):
        rec.save_recording(tmp_path / "out_full.npz", channels(n_rollouts=0))
    assert not (tmp_path / "out_full.npz").exists()


def test_zero_steps_are_refused_naming_the_key(tmp_path):
    refused(recording(tmp_path / NAME, channels(n_steps=0)), "key 'measured_angles'", "no time steps",
            "got (8, 0, 3)")


def test_one_channel_with_zero_rollouts_is_refused_naming_it(tmp_path):
    arrays = channels()
    arrays["measured_torques"] = np.zeros((0, T, 3))
    refused(recording(tmp_path / NAME, arrays), "key 'measured_torques'", "like 'measured_angles'", "got (0, 50, 3)")


def test_layout_mismatch_is_refused_before_reading_data(tmp_path, monkeypatch):
    path = recording(tmp_path / NAME, channels(n_rollouts=6))
    monkeypatch.setattr(np.lib.format, "read_array", lambda *a, **k: pytest.fail("data read"))
    refused(path, "expected S = 8 rollouts", n_rollouts=8)


# --- extra members ----------------------------------------------------------------------


def test_extra_members_are_ignored_and_never_read(tmp_path):
    """The release's index key, a text file, and a junk member declaring 50 GB: none is opened."""
    arrays = channels()
    extra = {"index.npy": npy(np.arange(S)), "README.txt": b"not an array", "junk.npy": header_only(HUGE)}
    path = recording(tmp_path / NAME, arrays, extra=extra, declare={"junk.npy": 50 * 10**9})
    loaded = rec.load_recording(path, n_rollouts=S, min_steps=T)
    assert list(loaded) == list(rec.CHANNELS)
    for key in rec.CHANNELS:
        np.testing.assert_array_equal(loaded[key], arrays[key])
    # copied unchanged (extra members and all) into the results tree
    source = tmp_path / "release"
    source.mkdir()
    (source / NAME).write_bytes(path.read_bytes())
    dest = acq.copy_local(source, "Sines", tmp_path / "out" / NAME, LAYOUT)
    assert dest.read_bytes() == path.read_bytes()


def test_channel_stored_without_npy_suffix_is_found(tmp_path):
    """np.load accepts a member named 'key' as well as 'key.npy'; so does load_recording."""
    arrays = channels()
    members = {key: npy(array) for key, array in arrays.items()}
    loaded = rec.load_recording(write_zip(tmp_path / NAME, members))
    np.testing.assert_array_equal(loaded["desired_torques"], arrays["desired_torques"])


# --- the bound, from the config ---------------------------------------------------------


def _local_config(source: Path, max_bytes) -> dict:
    return {"data": {"source": "local", "local_dir": str(source), "max_bytes": max_bytes}, "layout": LAYOUT}


def test_acquire_local_applies_data_max_bytes(tmp_path):
    source = tmp_path / "release"
    source.mkdir()
    recording(source / NAME)
    out = tmp_path / "out"
    too_large = r"Sines_full\.npz: arrays of 48000 bytes .*data\.max_bytes = 40000"
    with pytest.raises(rec.RecordingTooLarge, match=too_large):
        acq.acquire_recording(_local_config(source, 40_000), "Sines", out / NAME)
    assert not out.exists()
    assert acq.acquire_recording(_local_config(source, None), "Sines", out / NAME).is_file()  # None: the default bound


def test_acquire_edmond_applies_data_max_bytes_and_keeps_the_download(tmp_path, monkeypatch):
    """Too large for this config is not broken: the cached download stays (like a layout mismatch)."""
    cache = tmp_path / "cache"
    cache.mkdir()
    cached = recording(cache / NAME)
    monkeypatch.setattr(acq, "_edmond_download", lambda data, filename: cached)
    config = {"data": {"source": "edmond", "max_bytes": 1000, "edmond": {"doi": "10.1/x"}}, "layout": LAYOUT}
    with pytest.raises(rec.RecordingTooLarge, match=r"data\.max_bytes = 1000"):
        acq.acquire_recording(config, "Sines", tmp_path / "out" / NAME)
    assert cached.is_file() and not (tmp_path / "out").exists()


def test_release_files_apply_data_max_bytes(tmp_path):
    layout = {"n_blocks": 4, "n_test": 2, "n_validation": 1, "n_training": 3, "n_prefix": 10}
    root = tmp_path / "release"
    root.mkdir()
    counts = release.split_rollouts(layout)
    for split, n in counts.items():
        recording(root / f"Sines_{split}.npz", channels(n_rollouts=n, n_steps=T))
    recording(root / "Sim_Sines_full.npz", channels(n_rollouts=24, n_steps=60))
    data = {"source": "local", "local_dir": str(root), "splits": "release", "twin": "release", "max_bytes": 1000}
    with pytest.raises(rec.RecordingTooLarge, match=r"Sines_training\.npz: .*data\.max_bytes = 1000"):
        release.install_release_splits(data, "Sines", "real", tmp_path / "splits", layout)
    assert not (tmp_path / "splits").exists()
    with pytest.raises(rec.RecordingTooLarge, match=r"Sim_Sines_full\.npz: .*data\.max_bytes = 1000"):
        release.install_release_twin(data, "Sines", tmp_path / "sim" / "Sines_full.npz", layout)
    assert not (tmp_path / "sim").exists()
    del data["max_bytes"]  # absent: the default bound
    assert sorted(release.install_release_splits(data, "Sines", "real", tmp_path / "splits", layout)) == sorted(counts)
