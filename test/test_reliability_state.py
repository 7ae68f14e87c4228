"""Persistence of the reference state: exact round trip, atomic replace, corruption refused,
mismatched tests refused, and a tracker resumed from it gives the same numbers."""
from __future__ import annotations

import json

import numpy as np
import pytest

from stereo_dic.core import state as st
from stereo_dic.core.stereo.camera import same_rig
from stereo_dic.core.tracking.tracker import Tracker, TrackerSettings
from stereo_dic.errors import InputError
from stereo_dic.synthetic.rig import default_rig
from stereo_dic.synthetic.speckle import SpecklePattern, render_speckle

H, W = 96, 128


def _speckle(shift: float = 0.0, *, seed: int = 0, dtype=np.uint8) -> np.ndarray:
    pattern = SpecklePattern.random(W, H, speckle_radius_px=2.5, seed=7)
    img = render_speckle(pattern, (H, W), seed=seed, noise_std=0.5,
                         displacement=lambda X, Y: (0.0 * X + shift, 0.0 * Y))
    if dtype == np.uint16:
        return img.astype(np.uint16) * 257
    if dtype == np.float32:
        return img.astype(np.float32) / 255.0
    return img


def _grid(rows=4, cols=6):
    ys, xs = np.mgrid[0:rows, 0:cols]
    pts = np.c_[20.0 + 15 * xs.ravel(), 20.0 + 15 * ys.ravel()]
    return pts, (rows, cols)


def _save(tmp_path, *, dtype=np.uint8, stereo=True, params=None, rig=None):
    pts, grid = _grid()
    valid = np.ones(len(pts), bool)
    valid[3] = False
    kw = {}
    if stereo:
        kw = dict(right_image=_speckle(1.5, seed=1, dtype=dtype), right_points=pts + [1.5, 0.0],
                  right_valid=valid.copy())
    return st.save_reference_state(
        tmp_path / "state", left_image=_speckle(dtype=dtype), points=pts, grid_shape=grid,
        valid=valid, reference_stamp_ns=1_000_000_123, ids=np.arange(len(pts)), rig=rig,
        params=params or {"tracker.subset_size": 21, "tracker.step": 10}, **kw)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32])
def test_round_trip_is_exact(tmp_path, dtype):
    saved = _save(tmp_path, dtype=dtype)
    loaded = st.load_reference_state(tmp_path / "state")
    assert loaded.fingerprint == saved.fingerprint and len(saved.fingerprint) == 64
    for name in ("left_image", "right_image", "points", "valid", "right_points",
                 "right_valid", "ids"):
        a, b = getattr(saved, name), getattr(loaded, name)
        assert a.dtype == b.dtype and a.shape == b.shape, name
        np.testing.assert_array_equal(a, b, err_msg=name)
    assert loaded.grid_shape == (4, 6) and loaded.reference_stamp_ns == 1_000_000_123
    assert loaded.params == {"tracker.subset_size": 21, "tracker.step": 10}
    files = sorted(p.name for p in (tmp_path / "state").iterdir())
    assert files == ["CURRENT", f"ref-{saved.fingerprint[:16]}"]
    image = "left.png" if dtype != np.float32 else "left.npy"
    assert (tmp_path / "state" / f"ref-{saved.fingerprint[:16]}" / image).is_file()


def test_calibration_is_kept_exactly_and_as_ros_yaml(tmp_path):
    from stereo_dic.ros.camera_info import load_calibration_dir
    rig = default_rig(W, H, field_width=0.06)
    saved = _save(tmp_path, rig=rig)
    loaded = st.load_reference_state(tmp_path / "state")
    assert same_rig(loaded.rig, rig, rtol=0)
    folder = tmp_path / "state" / f"ref-{saved.fingerprint[:16]}" / "calibration"
    from_yaml = load_calibration_dir(folder)  # what ROS tools see: the same camera
    assert same_rig(from_yaml, rig.in_left_frame(), rtol=1e-6)


def test_a_second_save_replaces_the_first_and_clears_its_progress(tmp_path):
    first = _save(tmp_path)
    st.save_progress(tmp_path / "state", first, stamp_ns=5, frames_done=3,
                     displacement=np.zeros((24, 2)))
    assert st.load_progress(tmp_path / "state", first).frames_done == 3
    second = _save(tmp_path, params={"tracker.subset_size": 25})
    assert second.fingerprint != first.fingerprint
    assert st.load_reference_state(tmp_path / "state").fingerprint == second.fingerprint
    assert st.load_progress(tmp_path / "state", second) is None
    assert len(list((tmp_path / "state").glob("ref-*"))) == 1


def test_self_recalibrations_round_trip_exactly_and_belong_to_their_reference(tmp_path):
    from stereo_dic.core.stereo.camera import rodrigues
    folder, first = tmp_path / "state", _save(tmp_path)
    assert st.load_corrections(folder, first) == []
    turns = [("right", rodrigues([0.0, 8.7e-4, 0.0])), ("left", rodrigues([1e-4, 0.0, 3e-4]))]
    st.save_corrections(folder, first, turns)
    loaded = st.load_corrections(folder, first)
    assert [s for s, _ in loaded] == ["right", "left"]
    for (_, a), (_, b) in zip(turns, loaded, strict=True):
        np.testing.assert_array_equal(a, b)  # bit for bit: the resumed rig is the same rig
    second = _save(tmp_path, params={"tracker.subset_size": 25})  # a new reference
    assert st.load_corrections(folder, second) == [] and not (folder / st.CORRECTIONS).exists()
    st.save_corrections(folder, second, [("right", 2 * np.eye(3))])  # not a rotation
    with pytest.raises(InputError, match="corrupt"):
        st.load_corrections(folder, second)
    st.clear_state(folder)
    assert not (folder / st.CORRECTIONS).exists()


def test_progress_round_trip_keeps_nan(tmp_path):
    s = _save(tmp_path)
    d = np.arange(48, dtype=float).reshape(24, 2) / 7
    d[5] = np.nan
    st.save_progress(tmp_path / "state", s, stamp_ns=99, frames_done=7, displacement=d)
    p = st.load_progress(tmp_path / "state", s)
    assert (p.stamp_ns, p.frames_done) == (99, 7)
    np.testing.assert_array_equal(p.displacement, d)


def test_an_interrupted_save_leaves_the_old_state(tmp_path, monkeypatch):
    first = _save(tmp_path)

    def crash(*a, **k):
        raise OSError("disk full")
    monkeypatch.setattr(st, "sync_tree", crash)
    with pytest.raises(OSError):
        _save(tmp_path, params={"other": 1})
    monkeypatch.undo()
    assert st.load_reference_state(tmp_path / "state").fingerprint == first.fingerprint
    assert not list((tmp_path / "state").glob(".ref-*"))  # the staging folder is gone


@pytest.mark.parametrize("damage", ["flip_image_byte", "truncate_arrays", "delete_image",
                                    "bad_current", "wrong_version", "manifest_not_json",
                                    "missing_folder", "edit_params"])
def test_a_corrupt_state_is_refused_with_a_clear_message(tmp_path, damage):
    s = _save(tmp_path)
    root = tmp_path / "state"
    folder = root / f"ref-{s.fingerprint[:16]}"
    if damage == "flip_image_byte":
        data = bytearray((folder / "left.png").read_bytes())
        data[len(data) // 2] ^= 0xFF
        (folder / "left.png").write_bytes(bytes(data))
    elif damage == "truncate_arrays":
        p = folder / "points.npz"
        p.write_bytes(p.read_bytes()[:50])
    elif damage == "delete_image":
        (folder / "right.png").unlink()
    elif damage == "bad_current":
        (root / "CURRENT").write_text("{not json")
    elif damage == "wrong_version":
        doc = json.loads((root / "CURRENT").read_text())
        (root / "CURRENT").write_text(json.dumps(dict(doc, version=99)))
    elif damage == "manifest_not_json":
        (folder / "manifest.json").write_text("")
    elif damage == "missing_folder":
        import shutil
        shutil.rmtree(folder)
    elif damage == "edit_params":
        m = json.loads((folder / "manifest.json").read_text())
        m["params"]["tracker.step"] = 5  # hand-edited: the fingerprint no longer fits
        (folder / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(InputError, match=r"reference state|version") as err:
        st.load_reference_state(root)
    assert "\n" not in str(err.value)


def test_no_state_is_a_clear_error(tmp_path):
    assert not st.has_reference_state(tmp_path)
    with pytest.raises(InputError, match="no reference state"):
        st.load_reference_state(tmp_path)


def test_a_state_of_another_test_is_refused(tmp_path):
    rig = default_rig(W, H, field_width=0.06)
    s = _save(tmp_path, rig=rig)
    st.check_compatible(s, params={"tracker.subset_size": 21, "unrelated": 3}, rig=rig,
                        image_shape=(H, W))
    with pytest.raises(InputError, match="subset_size is 25"):
        st.check_compatible(s, params={"tracker.subset_size": 25})
    with pytest.raises(InputError, match="calibration differs"):
        st.check_compatible(s, rig=default_rig(W, H, field_width=0.07))
    with pytest.raises(InputError, match=r"images are \(100, 128\)"):
        st.check_compatible(s, image_shape=(100, 128))


def test_inconsistent_state_is_not_saved(tmp_path):
    pts, grid = _grid()
    with pytest.raises(InputError, match="grid"):
        st.save_reference_state(tmp_path / "s", left_image=_speckle(), points=pts[:-1],
                                grid_shape=grid, valid=np.ones(len(pts), bool),
                                reference_stamp_ns=0)
    with pytest.raises(InputError, match="together"):
        st.save_reference_state(tmp_path / "s", left_image=_speckle(), points=pts,
                                grid_shape=grid, valid=np.ones(len(pts), bool),
                                reference_stamp_ns=0, right_image=_speckle())
    assert not st.has_reference_state(tmp_path / "s")


def test_a_tracker_resumed_from_the_state_tracks_like_the_original(tmp_path):
    """The resumed reference is bit-identical, so the resumed tracker gives the same u, v."""
    settings = TrackerSettings(subset_size=21, step=12)
    ref = _speckle()
    frames = [_speckle(0.3 * k, seed=k) for k in range(1, 5)]
    original = Tracker(settings)
    original.set_reference(ref)
    pts, grid = original.points, original.grid_shape
    st.save_reference_state(tmp_path / "state", left_image=ref, points=pts, grid_shape=grid,
                            valid=original.inside, reference_stamp_ns=0,
                            params={"subset_size": 21, "step": 12})
    expected = [original.track(f) for f in frames]

    loaded = st.load_reference_state(tmp_path / "state")
    resumed = Tracker(settings)
    resumed.set_reference(loaded.left_image, loaded.points, grid_shape=loaded.grid_shape,
                          valid=loaded.valid, initial_guess=np.zeros((len(loaded.points), 2)))
    got = [resumed.track(f) for f in frames]
    for e, g in zip(expected, got, strict=True):
        np.testing.assert_array_equal(e.valid, g.valid)
        np.testing.assert_allclose(g.u[g.valid], e.u[e.valid], atol=2e-3)
        np.testing.assert_allclose(g.v[g.valid], e.v[e.valid], atol=2e-3)
    assert np.abs(got[-1].u[got[-1].valid] - 1.2).max() < 0.05  # and both are right
