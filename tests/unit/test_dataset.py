"""Data set collection and files."""

import json

import numpy as np
import pytest

from shared import dataset as dataset_module
from shared.dataset import Dataset, collect
from shared.errors import DatasetError


def test_collection_matches_the_reference_ranges(dataset):
    assert dataset.u_steps.shape == (1200, 3) and dataset.y_mm.shape == (1200, 3)
    assert dataset.u_steps.min() == -1378 and dataset.u_steps.max() == 1764  # the reference implementation's data
    assert np.array_equal(dataset.u_steps, np.rint(dataset.u_steps))
    assert dataset.meta["seed"] == 0 and dataset.meta["fk_branches"].get("linear", 0) <= 1


def test_the_noise_seed_changes_the_measurements_not_the_commands(params, dataset):
    other = collect(params, seed=1)
    assert np.array_equal(other.u_steps, dataset.u_steps)
    noise = other.y_mm - dataset.y_mm
    assert 0 < np.abs(noise).max() < 0.2 and other.meta["seed"] == 1  # measurement noise only (sigma 0.02 mm)


def test_save_load_round_trip(tmp_path, dataset):
    path = dataset.save(tmp_path / "d.npz")
    back = Dataset.load(path)
    assert np.array_equal(back.u_steps, dataset.u_steps) and np.array_equal(back.y_mm, dataset.y_mm)
    assert back.meta == json.loads(json.dumps(dataset.meta))
    assert not list(tmp_path.glob("*.part"))


def test_unreadable_data_sets(tmp_path, dataset):
    with pytest.raises(DatasetError, match="no such"):
        Dataset.load(tmp_path / "missing.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(DatasetError, match="not a readable"):
        Dataset.load(junk)
    wrong = tmp_path / "wrong.npz"
    np.savez(wrong, u_steps=np.zeros((10, 2)), y_mm=np.zeros((10, 3)), meta=json.dumps({"format": "etdeepc-dataset/1"}))
    with pytest.raises(DatasetError, match=r"\(T, 3\)"):
        Dataset.load(wrong)
    truncated = tmp_path / "truncated.npz"
    full = dataset.save(tmp_path / "full.npz").read_bytes()
    truncated.write_bytes(full[: len(full) // 2])
    with pytest.raises(DatasetError, match="not a readable"):
        Dataset.load(truncated)
    listed = tmp_path / "listed.npz"
    np.savez(listed, u_steps=np.zeros((10, 3)), y_mm=np.zeros((10, 3)), meta=json.dumps([1, 2]))
    with pytest.raises(DatasetError, match="meta is a JSON list"):
        Dataset.load(listed)
    words = tmp_path / "words.npz"
    meta = json.dumps({"format": "etdeepc-dataset/1"})
    np.savez(words, u_steps=np.full((10, 3), "a"), y_mm=np.zeros((10, 3)), meta=meta)
    with pytest.raises(DatasetError, match="must be numeric"):
        Dataset.load(words)


def test_the_seed_sets_the_measurement_noise_not_the_commands(params, monkeypatch):
    commands = np.tile([917.0, -468.0, -399.0], (6, 1))
    monkeypatch.setattr(dataset_module, "ramp_and_hold_steps", lambda _params: commands)
    first, again, other = collect(params, seed=4), collect(params, seed=4), collect(params, seed=5)
    assert np.array_equal(first.y_mm, again.y_mm) and not np.array_equal(first.y_mm, other.y_mm)
    assert np.array_equal(first.u_steps, other.u_steps) and (first.meta["seed"], other.meta["seed"]) == (4, 5)


def test_outputs_of_another_length_than_the_inputs_are_refused(tmp_path):
    path = tmp_path / "short.npz"
    np.savez(path, u_steps=np.zeros((10, 3)), y_mm=np.zeros((9, 3)), meta=json.dumps({"format": "etdeepc-dataset/1"}))
    with pytest.raises(DatasetError, match=r"must both be \(T, 3\)"):
        Dataset.load(path)


def test_a_single_npy_array_under_an_npz_name_is_refused(tmp_path):
    path = tmp_path / "plain.npz"
    with path.open("wb") as handle:
        np.save(handle, np.zeros((10, 3)))
    with pytest.raises(DatasetError, match="one .npy array, not an .npz archive"):
        Dataset.load(path)


def test_an_archive_of_python_objects_is_named_so_and_never_unpickled(tmp_path):
    path = tmp_path / "objects.npz"
    np.savez(path, u_steps=np.array([object()] * 3, dtype=object), y_mm=np.zeros((3, 3)), meta="{}")
    with pytest.raises(DatasetError, match="it holds Python objects, which are never loaded from a file"):
        Dataset.load(path)


@pytest.mark.parametrize(("scale_u", "shift_y", "match"), [(10.0, 0.0, "u_steps reaches 17640 steps"),
                                                             (1e200, 0.0, "u_steps reaches 1.764e"),
                                                             (1.0, 1e6, r"y_mm reaches 1\.0000\de\+06 mm")])
def test_samples_out_of_the_arms_range_are_refused(tmp_path, dataset, scale_u, shift_y, match):
    scaled = Dataset(dataset.u_steps * scale_u, dataset.y_mm + shift_y, dataset.meta)
    with pytest.raises(DatasetError, match=match):
        Dataset.load(scaled.save(tmp_path / "scaled.npz"))


def test_a_non_finite_sample_is_named_by_its_array_and_place(tmp_path, dataset):
    y = dataset.y_mm.copy()
    y[7, 2] = np.nan
    with pytest.raises(DatasetError, match=r"y_mm\[7, 2\] is nan, not a finite number"):
        Dataset.load(Dataset(dataset.u_steps, y, dataset.meta).save(tmp_path / "nan.npz"))
