"""Exports read back (CSV by numpy, VTK XML by parsing, NPZ) equal the results bag's numbers."""
from __future__ import annotations

import base64
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from stereo_dic.cli.main import main as cli_main
from stereo_dic.errors import BagError, InputError
from stereo_dic.report.export import _OutputDir, export_run
from stereo_dic.ros.bag import BagWriter
from stereo_dic.ros.pointcloud import arrays_to_cloud

ROWS, COLS, FRAMES = 4, 6, 3
T0, DT = 1_700_000_000_123_456_789, 50_000_000


def _frame_arrays(k: int, rng: np.random.Generator, three_d: bool) -> dict[str, dict]:
    n = ROWS * COLS
    valid = np.ones(n, bool)
    valid[[3, 10]] = False
    valid[k + 15] = False  # a point lost in this frame only

    def f32(a):
        return np.where(valid, a, np.nan).astype(np.float32)

    j, i = np.meshgrid(np.arange(COLS), np.arange(ROWS))
    px, py = 100.0 + 20 * j.ravel(), 80.0 + 20 * i.ravel()
    track = {"x": f32(px), "y": f32(py), "u": f32(rng.normal(size=n)),
             "v": f32(rng.normal(size=n)), "zncc": f32(rng.uniform(0.9, 1.0, n)),
             "valid": valid.astype(np.uint8)}
    strain = {name: f32(rng.normal(scale=1e-3, size=n))
              for name in ("exx", "eyy", "exy", "e1", "e2", "von_mises")}
    out = {"/stereo/left/dic/track": track}
    if three_d:
        ref = np.stack([(px - 150) * 1e-4, (py - 110) * -1e-4, 1e-3 * np.sin(px)], axis=1)
        d = rng.normal(scale=1e-5, size=(n, 3)) * (k + 1)
        cur = ref + d
        points = {"x": f32(cur[:, 0]), "y": f32(cur[:, 1]), "z": f32(cur[:, 2]),
                  "dx": f32(d[:, 0]), "dy": f32(d[:, 1]), "dz": f32(d[:, 2]),
                  "zncc": f32(rng.uniform(0.8, 1.0, n)), "valid": valid.astype(np.uint8)}
        out["/stereo/right/dic/track"] = {**track, "u": f32(rng.normal(size=n))}
        out["/stereo/dic/points"] = points
        out["/stereo/dic/strain"] = {"x": points["x"], "y": points["y"], "z": points["z"],
                                     **strain, "valid": valid.astype(np.uint8)}
    else:
        out["/stereo/left/dic/strain2d"] = {"x": track["x"], "y": track["y"], **strain,
                                            "valid": valid.astype(np.uint8)}
    return out


def write_run(root: Path, *, three_d: bool = True) -> tuple[Path, list[dict]]:
    rng = np.random.default_rng(1)
    frames = [_frame_arrays(k, rng, three_d) for k in range(FRAMES)]
    root.mkdir(parents=True)
    with BagWriter(root / "results", storage="sqlite3") as bag:
        for k, clouds in enumerate(frames):
            stamp = T0 + k * DT
            # Topics of one pair interleave in a real run; write them in a varying order.
            for topic in sorted(clouds, reverse=bool(k % 2)):
                msg = arrays_to_cloud(clouds[topic], grid_shape=(ROWS, COLS), stamp_ns=stamp,
                                      frame_id="specimen")
                bag.write(topic, msg, stamp + 1000 * k)
    return root, frames


def read_csv(path: Path) -> tuple[list[str], list[str], np.ndarray]:
    header = path.read_text().splitlines()[0].split(",")
    names = [h.split(" [")[0] for h in header]
    units = [h.split(" [")[1].rstrip("]") if " [" in h else "" for h in header]
    data = np.genfromtxt(path, delimiter=",", skip_header=1, dtype=np.float64)
    # '%.9g' round-trips float32: the parsed value rounds back to the stored float32 exactly.
    return names, units, data.reshape(-1, len(names)).astype(np.float32)


def _decode(array: ET.Element) -> np.ndarray:
    dtypes = {"Float32": "<f4", "Float64": "<f8", "UInt8": "u1", "Int64": "<i8"}
    raw = base64.b64decode(array.text.strip())
    nbytes = int(np.frombuffer(raw[:8], "<u8")[0])
    values = np.frombuffer(raw[8:8 + nbytes], dtypes[array.get("type")])
    comps = int(array.get("NumberOfComponents", "1"))
    return values.reshape(-1, comps) if comps > 1 else values


def read_vts(path: Path) -> tuple[tuple[int, ...], dict[str, np.ndarray], np.ndarray]:
    root = ET.parse(path).getroot()
    assert root.get("type") == "StructuredGrid" and root.get("header_type") == "UInt64"
    extent = tuple(int(v) for v in root.find("StructuredGrid").get("WholeExtent").split())
    piece = root.find("StructuredGrid/Piece")
    arrays = {a.get("Name"): _decode(a) for a in piece.find("PointData")}
    points = _decode(piece.find("Points/DataArray"))
    return extent, arrays, points


def assert_same(a: np.ndarray, b: np.ndarray) -> None:
    np.testing.assert_array_equal(np.asarray(a, np.float64), np.asarray(b, np.float64))


def test_csv_rows_equal_the_bag_numbers_with_units(tmp_path):
    run, frames = write_run(tmp_path / "run")
    summary = export_run(run, formats=["csv"])
    assert summary.frames == FRAMES
    assert summary.out_dir == (run / "export").resolve()
    for k, clouds in enumerate(frames):
        names, units, data = read_csv(run / "export" / "csv" / f"frame_{k:05d}.csv")
        col = {n: data[:, i] for i, n in enumerate(names)}
        unit = dict(zip(names, units, strict=True))
        assert data.shape[0] == ROWS * COLS
        assert_same(col["index"], np.arange(ROWS * COLS))
        assert_same(col["row"], np.arange(ROWS * COLS) // COLS)
        assert_same(col["col"], np.arange(ROWS * COLS) % COLS)
        for name in ("x", "y", "z", "dx", "dy", "dz", "zncc", "valid"):
            assert_same(col[name], clouds["/stereo/dic/points"][name])
        for name in ("exx", "e1", "von_mises"):
            assert_same(col[name], clouds["/stereo/dic/strain"][name])
        assert_same(col["strain_valid"], clouds["/stereo/dic/strain"]["valid"])
        assert_same(col["strain_x"], clouds["/stereo/dic/strain"]["x"])
        for side in ("left", "right"):
            for name in ("x", "u", "zncc", "valid"):
                assert_same(col[f"{side}_{name}"], clouds[f"/stereo/{side}/dic/track"][name])
        assert unit["x"] == "m" and unit["dz"] == "m" and unit["left_u"] == "px"
        assert unit["exx"] == "1" and unit["valid"] == "1"
        assert np.isnan(col["x"][3]) and np.isnan(col["exx"][k + 15])
    index = (run / "export" / "csv" / "frames.csv").read_text().splitlines()
    assert index[0] == "frame,stamp_ns,points,valid,file"
    assert index[2] == f"1,{T0 + DT},{ROWS * COLS},{ROWS * COLS - 3},frame_00001.csv"


def test_csv_writes_nan_as_empty_cells(tmp_path):
    run, _ = write_run(tmp_path / "run")
    export_run(run, formats=["csv"])
    line = (run / "export" / "csv" / "frame_00000.csv").read_text().splitlines()[1 + 3]
    assert line.startswith("3,0,3,,") and "nan" not in line.lower()


def test_vtk_structured_grids_and_series_equal_the_bag_numbers(tmp_path):
    run, frames = write_run(tmp_path / "run")
    export_run(run, tmp_path / "out", formats=["vtk"])
    vtk_dir = tmp_path / "out" / "vtk"
    pvd = ET.parse(vtk_dir / "series.pvd").getroot()
    sets = pvd.findall("Collection/DataSet")
    assert [s.get("file") for s in sets] == [f"frame_{k:05d}.vts" for k in range(FRAMES)]
    np.testing.assert_allclose([float(s.get("timestep")) for s in sets],
                               np.arange(FRAMES) * DT * 1e-9, atol=1e-9)
    known_ref = None
    for k, clouds in enumerate(frames):
        extent, arrays, points = read_vts(vtk_dir / f"frame_{k:05d}.vts")
        assert extent == (0, COLS - 1, 0, ROWS - 1, 0, 0)
        pts = clouds["/stereo/dic/points"]
        for name in ("x", "dz", "valid"):
            assert_same(arrays[name], pts[name])
        assert_same(arrays["e2"], clouds["/stereo/dic/strain"]["e2"])
        assert_same(arrays["right_u"], clouds["/stereo/right/dic/track"]["u"])
        assert_same(arrays["displacement"][:, 1], pts["dy"])
        # Geometry: the reference configuration x - dx (float64 of the float32 fields)...
        ref = np.stack([pts[a].astype(np.float64) - pts["d" + a] for a in "xyz"], axis=1)
        if known_ref is not None:  # ...taken from earlier frames where this one has none
            lost = ~np.isfinite(ref[:, 0])
            ref[lost] = known_ref[lost]
        hidden = ~np.isfinite(ref[:, 0])
        np.testing.assert_array_equal(points[~hidden], ref[~hidden])
        assert_same(arrays["vtkGhostType"], np.where(hidden, 2, 0))
        assert hidden[3] and hidden[10]  # never valid
        known_ref = ref
    # Frame 1 lost point 16, which frame 0 had: its geometry comes from frame 0.
    _, arrays1, points1 = read_vts(vtk_dir / "frame_00001.vts")
    assert arrays1["vtkGhostType"][16] == 0 and np.isnan(arrays1["x"][16])


def test_npz_and_a_2d_run(tmp_path):
    run, frames = write_run(tmp_path / "run2d", three_d=False)
    summary = export_run(run / "results", tmp_path / "out", formats=["npz", "csv", "vtk"])
    assert len(summary.files["npz"]) == FRAMES
    for k, clouds in enumerate(frames):
        with np.load(tmp_path / "out" / "npz" / f"frame_{k:05d}.npz") as z:
            assert int(z["stamp_ns"]) == T0 + k * DT
            assert tuple(z["grid_shape"]) == (ROWS, COLS)
            fields = list(z["fields"])
            units = dict(zip(fields, z["units"], strict=True))
            s2d = clouds["/stereo/left/dic/strain2d"]
            for name in ("exx", "eyy", "exy", "e1", "e2", "von_mises", "x", "y"):
                assert_same(z[name], s2d[name])
                assert z[name].dtype == np.float32
            assert_same(z["valid"], s2d["valid"])  # no points cloud in 2D: no clash
            assert_same(z["left_u"], clouds["/stereo/left/dic/track"]["u"])
            assert units["x"] == "px" and units["left_v"] == "px" and units["e1"] == "1"
        _, arrays, points = read_vts(tmp_path / "out" / "vtk" / f"frame_{k:05d}.vts")
        track = clouds["/stereo/left/dic/track"]
        ok = track["valid"].astype(bool)
        np.testing.assert_array_equal(points[ok, :2], np.stack([track["x"], track["y"]],
                                                               axis=1)[ok])
        assert_same(arrays["displacement"][:, 0], track["u"])


def test_cli_export_writes_the_chosen_formats(tmp_path, capsys):
    run, _ = write_run(tmp_path / "run")
    assert cli_main(["export", str(run), "--format", "csv", "npz"]) == 0
    assert "exported 3 frame(s)" in capsys.readouterr().out
    assert len(list((run / "export" / "csv").glob("frame_*.csv"))) == FRAMES
    assert len(list((run / "export" / "npz").glob("*.npz"))) == FRAMES
    assert not (run / "export" / "vtk").exists()
    # A second export into the same folder refuses to mix runs unless --overwrite.
    assert cli_main(["export", str(run)]) == 1
    assert "not empty" in capsys.readouterr().err
    assert cli_main(["export", str(run), "--overwrite"]) == 0


def test_bad_inputs_end_with_one_clear_error(tmp_path, capsys):
    assert cli_main(["export", str(tmp_path / "nothing")]) == 1
    assert "neither a results bag" in capsys.readouterr().err
    run, _ = write_run(tmp_path / "run")
    with pytest.raises(InputError, match="unknown export format"):
        export_run(run, formats=["xls"])
    with pytest.raises(BagError, match="none of the result topics"):
        export_run(run, formats=["csv"], namespace="/other")
    assert not list(tmp_path.glob("**/*.tmp"))


def test_mismatched_cloud_sizes_are_rejected(tmp_path):
    root = tmp_path / "run"
    root.mkdir()
    with BagWriter(root / "results", storage="sqlite3") as bag:
        a = arrays_to_cloud({"x": np.zeros(6, np.float32)}, grid_shape=(2, 3), stamp_ns=T0)
        b = arrays_to_cloud({"exx": np.zeros(4, np.float32)}, grid_shape=(2, 2), stamp_ns=T0)
        bag.write("/stereo/dic/points", a, T0)
        bag.write("/stereo/dic/strain", b, T0)
    with pytest.raises(InputError, match="differ in size"):
        export_run(root, formats=["csv"])


def test_output_paths_never_escape_the_output_folder(tmp_path):
    out = _OutputDir(tmp_path / "out")
    with pytest.raises(InputError, match="outside"):
        out.write_bytes(b"x", "..", "escaped.csv")
    with pytest.raises(InputError, match="outside"):
        out.write_bytes(b"x", str(tmp_path / "abs.csv"))
    assert not (tmp_path / "escaped.csv").exists() and not (tmp_path / "abs.csv").exists()
    assert out.write_bytes(b"ok", "csv", "a.csv").read_bytes() == b"ok"


def test_a_2d_run_with_scale_labels_its_strain_positions_in_metres(tmp_path):
    run, _ = write_run(tmp_path / "run2d", three_d=False)
    (run / "summary.json").write_text('{"frames": [], "scale": 2e-5}')
    export_run(run, formats=["csv"])
    names, units, _ = read_csv(run / "export" / "csv" / "frame_00000.csv")
    unit = dict(zip(names, units, strict=True))
    assert unit["x"] == "m" and unit["left_x"] == "px" and unit["exx"] == "1"


@pytest.mark.slow
def test_process_a_rendered_stereo_bag_then_export_the_strain(tmp_path):
    """`stereo-dic process` on rendered pairs of a plate stretched to exx = 0.25 % and 0.5 %
    (eyy = -0.3 exx), then `stereo-dic export`: the CSV strain is the applied one."""
    from strain_helpers import FIELD_WIDTH, HEIGHT, WIDTH, plate_pattern, render_plate

    from stereo_dic.ros.camera_info import stereo_camera_infos
    from stereo_dic.ros.image import array_to_image
    from stereo_dic.synthetic.rig import default_rig

    rig = default_rig(WIDTH, HEIGHT, field_width=FIELD_WIDTH)
    pattern, _ = plate_pattern()
    applied = (0.0, 0.0025, 0.005)
    with BagWriter(tmp_path / "input", storage="sqlite3") as bag:
        for k, exx in enumerate(applied):
            stamp = T0 + k * DT
            lx, ly = np.sqrt(1 + 2 * exx), np.sqrt(1 - 0.6 * exx)

            def displacement(X, Y, lx=lx, ly=ly):
                return (lx - 1) * X, (ly - 1) * Y

            infos = stereo_camera_infos(rig, stamp_ns=stamp)
            for side, cam, info in (("left", rig.left, infos[0]), ("right", rig.right, infos[1])):
                image = render_plate(cam, pattern, displacement=displacement if exx else None,
                                     seed=2 * k + (side == "right"))
                bag.write(f"/stereo/{side}/camera_info", info, stamp)
                bag.write(f"/stereo/{side}/image_raw",
                          array_to_image(image, stamp_ns=stamp,
                                         frame_id=f"{side}_camera_optical_frame"), stamp)
    assert cli_main(["process", str(tmp_path / "input"), "--out", str(tmp_path / "run")]) == 0
    assert cli_main(["export", str(tmp_path / "run"), "--format", "csv", "vtk"]) == 0
    for k, exx in enumerate(applied):
        names, units, data = read_csv(tmp_path / "run" / "export" / "csv" / f"frame_{k:05d}.csv")
        col = {n: data[:, i] for i, n in enumerate(names)}
        ok = col["strain_valid"] == 1
        assert ok.sum() > 1000
        assert abs(np.mean(col["exx"][ok]) - exx) < 30e-6
        assert abs(np.mean(col["eyy"][ok]) + 0.3 * exx) < 30e-6
        assert np.std(col["exx"][ok]) < 50e-6
    pvd = ET.parse(tmp_path / "run" / "export" / "vtk" / "series.pvd").getroot()
    assert len(pvd.findall("Collection/DataSet")) == len(applied)


def test_a_message_far_out_of_order_is_reported(tmp_path):
    root = tmp_path / "run"
    root.mkdir()
    with BagWriter(root / "results", storage="sqlite3") as bag:
        for k in range(10):
            cloud = arrays_to_cloud({"x": np.zeros(6, np.float32)}, grid_shape=(2, 3),
                                    stamp_ns=T0 + k * DT)
            bag.write("/stereo/dic/points", cloud, T0 + k * DT)
        late = arrays_to_cloud({"exx": np.zeros(6, np.float32)}, grid_shape=(2, 3), stamp_ns=T0)
        bag.write("/stereo/dic/strain", late, T0 + 10 * DT)
    with pytest.raises(BagError, match="out of order"):
        export_run(root, formats=["npz"])
