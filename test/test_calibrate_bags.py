"""`stereo-dic make-bag calibration` -> `stereo-dic calibrate` against the bag's truth.json.

End to end through the command line (``stereo_dic.cli.main.main``): the rendered bag, the bag
reader, detection, view management, the bundle adjustment and the YAML files. The calibration
targets (fx, fy within 0.1 %, cx, cy within 0.5 px, baseline within 0.1 %, stereo rotation
within 0.01 deg, stereo rms < 0.05 px) are checked on bags of a wide-angle rig
(``--distance 0.2``: fx = 985 px at 640 px, a 36 deg field). On the default demo rig
(fx = 2460 px, a 14.6 deg field) the principal point of any realistic set is uncertain by
~0.3-0.5 px (the reported 1 sigma), so there the errors are checked against the reported
uncertainty instead (docs/calibration.md has the numbers).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from stereo_dic.cli.cmd_make_bag import calibrate_hint
from stereo_dic.cli.main import main
from stereo_dic.core.stereo.camera import rotation_angle
from stereo_dic.ros.camera_info import load_calibration_dir
from stereo_dic.synthetic.faults import bump_camera
from stereo_dic.synthetic.scenarios import plan_scenario, settings_with, write_plan, write_scenario
from stereo_dic.synthetic.truth import load_truth

WIDE = 0.2  # camera distance (m) of the wide-angle rig: the same 0.13 m field, fx 985 px


def calibrate_argv(bag: Path, out: Path) -> list[str]:
    """`stereo-dic calibrate` arguments describing the bag's target (what make-bag prints)."""
    target = json.loads((bag / "truth.json").read_text())["target"]
    argv = calibrate_hint(str(bag), target).replace("CALIB_DIR", str(out)).split()[2:]
    if target["kind"] == "circles":
        argv += ["--diameter", repr(target["diameter"])]
    return argv + ["--quiet"]


def calibration_errors(bag: Path, out: Path) -> dict:
    """Errors of the calibration in ``out`` against the truth of ``bag`` (worst camera)."""
    truth = load_truth(bag).rig.in_left_frame()
    rig = load_calibration_dir(out)
    report = json.loads((out / "report.json").read_text())
    pairs = ((rig.left, truth.left), (rig.right, truth.right))
    return {
        "fx_pct": max(abs(c.K[0, 0] / t.K[0, 0] - 1) for c, t in pairs) * 100,
        "fy_pct": max(abs(c.K[1, 1] / t.K[1, 1] - 1) for c, t in pairs) * 100,
        "c_px": max(float(np.abs(c.K[:2, 2] - t.K[:2, 2]).max()) for c, t in pairs),
        "baseline_pct": abs(rig.baseline / truth.baseline - 1) * 100,
        "rotation_deg": float(np.degrees(rotation_angle(rig.R @ truth.R.T))),
        "stereo_rms_px": report["rms_px"]["stereo"],
        "sigma": report["uncertainty_1sigma"],
        "views_used": len(report["views_used"]),
        "views_rejected": report["views_rejected"],
        "fixed": {side: info["fixed"] for side, info in report["distortion_fixed"].items()},
        "k3_shift_px": {side: info["k3_shift_px"]
                        for side, info in report["distortion_fixed"].items()},
        "dist": {"left": rig.left.dist, "right": rig.right.dist},
        "truth_dist": {"left": truth.left.dist, "right": truth.right.dist},
    }


def make_and_calibrate(tmp_path: Path, target: str, frames: int, **settings) -> dict:
    bag, out = tmp_path / f"{target}_bag", tmp_path / f"{target}_calib"
    write_scenario("calibration", bag, settings_with(target=target, frames=frames, seed=3,
                                                     **settings))
    assert main(["calibrate", *calibrate_argv(bag, out)]) == 0
    return calibration_errors(bag, out)


def assert_meets_issue_targets(err: dict) -> None:
    assert err["fx_pct"] < 0.1 and err["fy_pct"] < 0.1, err
    assert err["c_px"] < 0.5, err
    assert err["baseline_pct"] < 0.1, err
    assert err["rotation_deg"] < 0.01, err
    assert err["stereo_rms_px"] < 0.05, err


def test_chessboard_bag_meets_the_targets(tmp_path: Path) -> None:
    err = make_and_calibrate(tmp_path, "chessboard", 24, distance=WIDE)
    assert_meets_issue_targets(err)
    assert err["views_used"] == 24 and not err["views_rejected"]
    # 36 deg field: a unit k3 moves the image corner ~2 px, so k3 is estimated
    assert err["fixed"] == {"left": [], "right": []}, err["k3_shift_px"]
    assert min(err["k3_shift_px"].values()) > 1.0


DEMO_BAG = Path(__file__).resolve().parents[1] / "bags" / "calibration"


@pytest.mark.skipif(not (DEMO_BAG / "truth.json").is_file(), reason="bags/calibration missing")
def test_demo_bag_holds_the_unobservable_k3(tmp_path: Path) -> None:
    """The bundled narrow-lens bag (14.6 deg field): the automatic rule holds k3 = 0 and the
    recovered radial terms come close to the truth, where a free k3 spends itself on noise
    (k3 = -27.6 +- 50, k2 = 0.79 against 0.12); nothing else gets worse."""
    runs = {}
    for name, extra in (("auto", []), ("free", ["--free-k3"])):
        out = tmp_path / name
        assert main(["calibrate", *calibrate_argv(DEMO_BAG, out), *extra]) == 0
        runs[name] = calibration_errors(DEMO_BAG, out)
    auto, free = runs["auto"], runs["free"]
    assert auto["fixed"] == {"left": ["k3"], "right": ["k3"]}
    assert max(auto["k3_shift_px"].values()) < 0.02
    assert free["fixed"] == {"left": [], "right": []}
    for side in ("left", "right"):
        d, t = auto["dist"][side], auto["truth_dist"][side]
        sigma = auto["sigma"][f"{side}_dist"]
        assert d[4] == 0.0 and sigma["k3"] == 0.0
        assert abs(d[0] / t[0] - 1) < 0.10, (side, d)
        assert abs(d[1] - t[1]) < 3 * sigma["k2"] and abs(d[1]) < 0.4, (side, d, sigma)
        # free, the same term is visibly unobservable: 1 sigma of k3 in the tens
        assert free["sigma"][f"{side}_dist"]["k3"] > 10
    assert auto["fx_pct"] < 0.1 and auto["fy_pct"] < 0.1 and auto["baseline_pct"] < 0.1
    for key in ("fx_pct", "fy_pct", "c_px", "baseline_pct", "rotation_deg"):
        assert auto[key] <= free[key], (key, auto[key], free[key])
    assert auto["stereo_rms_px"] < 1.001 * free["stereo_rms_px"] < 0.05


@pytest.mark.slow
@pytest.mark.parametrize(("target", "views"), [("charuco", 40), ("circles", 30)])
def test_charuco_and_circle_bags_meet_the_targets(tmp_path: Path, target: str,
                                                  views: int) -> None:
    # ChArUco corners are ~1.3 x noisier than chessboard ones (the refinement window stays off
    # the markers), and a few strongly tilted views come out wrong and are rejected: more views
    err = make_and_calibrate(tmp_path, target, views, distance=WIDE)
    assert_meets_issue_targets(err)
    assert err["views_used"] >= 0.8 * views, err["views_rejected"]


@pytest.mark.slow
def test_default_demo_rig_bag_is_as_good_as_its_uncertainty(tmp_path: Path) -> None:
    """The default (narrow-lens) rig: scale targets met, principal points and rotation within
    3 reported sigma (a wrong uncertainty would fail here too)."""
    err = make_and_calibrate(tmp_path, "chessboard", 28)
    sigma = err["sigma"]
    assert err["fx_pct"] < 0.1 and err["fy_pct"] < 0.1, err
    assert err["baseline_pct"] < 0.1 and err["stereo_rms_px"] < 0.05, err
    worst_c_sigma = max(sigma[f"{side}_{c}_px"] for side in ("left", "right")
                        for c in ("cx", "cy"))
    assert err["c_px"] < 3 * worst_c_sigma, err
    assert err["rotation_deg"] < 3 * sigma["rotation_deg"], err


def test_bag_without_a_target_fails_with_one_line(tmp_path: Path, capsys) -> None:
    plan = plan_scenario("calibration", settings_with(frames=3, width=160, height=128))
    for frame in plan.frames:  # the board held far to the side: blank, noisy images
        R, t = frame.target_pose
        frame.target_pose = (R, t + [5.0, 0.0, 0.0])
    bag = tmp_path / "blank"
    write_plan(plan, bag)
    code = main(["calibrate", *calibrate_argv(bag, tmp_path / "calib")])
    assert code != 0
    err_lines = [ln for ln in capsys.readouterr().err.splitlines() if "error" in ln]
    assert len(err_lines) == 1 and "not found in any of the 3 stereo pairs" in err_lines[0]
    assert not (tmp_path / "calib").exists()


def test_blurred_and_wrong_views_are_rejected_and_reported(tmp_path: Path, capsys) -> None:
    plan = plan_scenario("calibration", settings_with(frames=14, seed=4, distance=WIDE))
    for k in (9, 10):  # out of focus in both cameras
        plan.frames[k].blur_px = (2.5, 2.5)
    plan.frames[11].right = bump_camera(plan.rig.right, rotation_deg=0.5)  # knocked camera
    bag, out = tmp_path / "faulty", tmp_path / "calib"
    write_plan(plan, bag)
    assert main(["calibrate", *calibrate_argv(bag, out)]) == 0
    err = calibration_errors(bag, out)
    stamps = {f"stamp {plan.stamp_ns(k)}": k for k in range(14)}
    rejected = {stamps[r["view"]]: r["reason"] for r in err["views_rejected"]}
    assert set(rejected) == {9, 10, 11}, rejected
    assert rejected[9].startswith("blurred") and rejected[10].startswith("blurred")
    assert rejected[11].startswith("outlier")
    assert err["views_used"] == 11
    assert err["stereo_rms_px"] < 0.05 and err["fx_pct"] < 0.1 and err["baseline_pct"] < 0.1
    printed = capsys.readouterr().out
    assert printed.count("rejected stamp") == 3, printed
