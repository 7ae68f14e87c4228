"""The README's Python example runs as written and gives the true bulge of a rendered scenario."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from stereo_dic.ros.camera_info import save_calibration_dir
from stereo_dic.synthetic.scenarios import plan_scenario, render_plan, settings_with, truth_of_plan

README = Path(__file__).resolve().parents[1] / "README.md"


def _python_example() -> str:
    text = README.read_text()
    section = text.split("## From Python", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_readme_example_measures_the_bulge(tmp_path, monkeypatch):
    plan = plan_scenario("bulge", settings_with(width=640, height=512, frames=3, seed=4))
    frames = list(render_plan(plan))
    truth = truth_of_plan(plan)
    save_calibration_dir(tmp_path / "calib", plan.rig)
    monkeypatch.chdir(tmp_path)
    scope = {"left_images": [f[2] for f in frames], "right_images": [f[3] for f in frames]}
    exec(compile(_python_example(), str(README), "exec"), scope)  # noqa: S102 - our own README

    pts, strain = scope["pts"], scope["strain"]
    assert pts.valid.mean() > 0.6
    left_px = scope["left"].points[pts.valid]
    true_d = truth.displacement(len(frames) - 1, left_px)       # left optical frame
    # lengths of the displacement vectors do not depend on the frame they are expressed in
    err = np.linalg.norm(pts.dxyz[pts.valid], axis=1) - np.linalg.norm(true_d, axis=1)
    assert np.sqrt(np.mean(err**2)) < 5e-6            # 1/100,000 of 0.5 m, RMS
    assert np.abs(err).max() < 15e-6
    assert np.nanmax(np.abs(pts.dxyz[:, 2])) > 0.5 * np.abs(true_d).max()
    assert np.isfinite(strain.e1[strain.valid]).all() and strain.valid.any()
