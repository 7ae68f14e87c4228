"""The HTML report and `stereo-dic report` on a small results bag written here."""
from __future__ import annotations

import base64
import json
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from report_helpers import ROWS, W, synthetic_run, write_results_dir

from stereo_dic.cli.main import main
from stereo_dic.errors import InputError
from stereo_dic.report.figures import demo_picture
from stereo_dic.report.html import ReportSettings, write_report
from stereo_dic.report.run_data import load_run

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
VOID = {"meta", "img", "br", "hr", "link", "input"}


class PageParser(HTMLParser):
    """Collects images, links and text, and checks that every tag is closed in order."""

    def __init__(self) -> None:
        super().__init__()
        self.stack: list[str] = []
        self.images: list[dict[str, str]] = []
        self.links: list[str] = []
        self.text: list[str] = []
        self.errors: list[str] = []

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "img":
            self.images.append(attrs)
        if tag == "a" and "href" in attrs:
            self.links.append(attrs["href"])
        if tag not in VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag):
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"unexpected </{tag}> with open {self.stack[-3:]}")
        else:
            self.stack.pop()

    def handle_data(self, data):
        self.text.append(data)


def parse(path: Path) -> PageParser:
    parser = PageParser()
    parser.feed(path.read_text(encoding="utf-8"))
    parser.close()
    assert not parser.errors, parser.errors
    assert parser.stack == [], f"unclosed tags {parser.stack}"
    return parser


def check_page_references_every_figure(index: Path) -> PageParser:
    page = parse(index)
    pngs = sorted(p.name for p in index.parent.glob("*.png"))
    assert pngs, "no figure written"
    embedded = {}
    for img in page.images:
        src = img["src"]
        assert src.startswith("data:image/png;base64,")
        embedded[img["data-file"]] = base64.b64decode(src.split(",", 1)[1])
    assert sorted(embedded) == pngs
    for name, data in embedded.items():
        assert data.startswith(PNG_MAGIC)
        assert data == (index.parent / name).read_bytes()
        assert name in page.links
    return page


def test_report_page_embeds_and_links_every_figure(tmp_path):
    run = synthetic_run()
    index = write_report(run, tmp_path / "rep",
                         settings=ReportSettings(probes=((160.0, 120.0),), frames=(0, -1)))
    assert index == tmp_path / "rep" / "index.html"
    page = check_page_references_every_figure(index)
    names = {p.name for p in index.parent.glob("*.png")}
    assert {"maps_frame_0000.png", "maps_frame_0004.png", "strain_curves.png", "probes.png",
            "quality.png", "calibration.png"} == names
    text = " ".join(page.text)
    assert "lighting changed by 12 %" in text  # the warning
    assert "rms_px.stereo" in text and "0.21" in text and "baseline_m" in text
    assert "view_18: target not found" in text  # the calibration summary
    assert "row 6, col 7" in text  # the probe's nearest grid point


def test_report_without_calibration_or_image(tmp_path):
    run = synthetic_run(three_d=False, with_image=False, calibration=False)
    index = write_report(run, tmp_path, settings=ReportSettings(fields=("u", "e1")))
    page = check_page_references_every_figure(index)
    text = " ".join(page.text)
    assert "No calibration report found" in text
    assert "2D DIC" in text
    assert not (tmp_path / "calibration.png").exists()
    with pytest.raises(InputError, match="no field"):
        write_report(run, tmp_path / "x", settings=ReportSettings(fields=("dz",)))


def test_results_bag_reads_back_to_the_same_arrays(tmp_path):
    run = synthetic_run()
    root = write_results_dir(run, tmp_path / "run")
    back = load_run(root)
    assert sorted(back.series) == sorted(run.series)
    assert back.grid_shape == (ROWS, run.n_points // ROWS)
    np.testing.assert_array_equal(back.stamps, run.stamps)
    for role, series in run.series.items():
        for name, arr in series.fields.items():
            got = back.series[role].fields[name]
            want = arr.astype(bool) if name == "valid" else arr.astype(np.float32)
            np.testing.assert_array_equal(got, want, err_msg=f"{role}.{name}")
    np.testing.assert_array_equal(back.reference_image, run.reference_image)
    assert back.calibration["rms_px"]["stereo"] == 0.21
    assert back.summary_values("epipolar_rms_px")[2] == pytest.approx(0.07)


def test_reference_image_from_the_input_bag_named_in_the_summary(tmp_path):
    run = synthetic_run()
    root = write_results_dir(run, tmp_path / "run", image_in="input")
    np.testing.assert_array_equal(load_run(root).reference_image, run.reference_image)
    # the input bag gone: no background image, no error
    import shutil

    shutil.rmtree(tmp_path / "run_input")
    assert load_run(root).reference_image is None


def test_report_command_on_a_results_bag(tmp_path, capsys):
    root = write_results_dir(synthetic_run(), tmp_path / "run")
    assert main(["report", str(root), "--probe", "160,120", "--probe", "60,40",
                 "--frames", "1,-1", "--fields", "dz,e1"]) == 0
    index = root / "report" / "index.html"
    assert str(index) in capsys.readouterr().out
    check_page_references_every_figure(index)
    assert (root / "report" / "probes.png").exists()
    assert (root / "report" / "maps_frame_0001.png").exists()


def test_report_command_2d_job_with_calibration_path_in_summary(tmp_path):
    run = synthetic_run(three_d=False, calibration=True)
    root = write_results_dir(run, tmp_path / "run", storage="sqlite3")
    # move the calibration elsewhere and point at it from summary.json
    cal_dir = tmp_path / "calib"
    cal_dir.mkdir()
    (root / "calibration" / "report.json").rename(cal_dir / "report.json")
    summary = json.loads((root / "summary.json").read_text())
    summary["calibration"] = str(cal_dir)
    (root / "summary.json").write_text(json.dumps(summary))
    out = tmp_path / "elsewhere"
    assert main(["report", str(root), "--out", str(out), "--x-axis", "frame", "--frames", "-1",
                 "--fields", "v,von_mises"]) == 0
    page = check_page_references_every_figure(out / "index.html")
    assert str(cal_dir / "report.json") in " ".join(page.text)


def test_report_command_errors_are_one_line(tmp_path, capsys):
    assert main(["report", str(tmp_path / "missing")]) == 1
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["report", str(tmp_path / "empty")]) == 1
    assert "no results bag" in capsys.readouterr().err
    root = write_results_dir(synthetic_run(), tmp_path / "run")
    assert main(["report", str(root), "--frames", "99"]) == 1
    assert "outside the run" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["report", str(root), "--probe", "12"])


def test_demo_picture_from_a_results_folder(tmp_path):
    import cv2

    root = write_results_dir(synthetic_run(), tmp_path / "run")
    out = demo_picture(root, tmp_path / "demo.png")
    img = cv2.imread(str(out))
    assert img is not None and img.shape[1] == round(6.2 * 2 * 110)
    assert img.shape[0] > 300
    # the reference speckle shows around the maps: many distinct grey levels
    greys = img[(img[:, :, 0] == img[:, :, 1]) & (img[:, :, 1] == img[:, :, 2])][:, 0]
    assert len(np.unique(greys)) > 50
    assert W < img.shape[1]


@pytest.mark.slow
@pytest.mark.ros
def test_report_of_a_real_process_run(tmp_path):
    """make a plate bag -> `stereo-dic process` -> `stereo-dic report`: the maps show the truth."""
    from nodes_scene import PlateMotion, make_stereo_bag

    motions = [PlateMotion(), PlateMotion((2e-4, 0.0, 3e-4), 0.001),
               PlateMotion((4e-4, 1e-4, 6e-4), 0.002)]
    make_stereo_bag(tmp_path / "plate", motions)
    out = tmp_path / "run"
    assert main(["process", str(tmp_path / "plate"), "--out", str(out), "--quiet"]) == 0
    assert main(["report", str(out), "--probe", "160,128"]) == 0
    check_page_references_every_figure(out / "report" / "index.html")
    run = load_run(out)
    assert run.is_3d and run.n_frames == 3 and run.reference_image is not None
    # the last frame moved the plate 0.6 mm along its normal: the mapped dz says so
    dz = run.field("dz")[-1]
    assert np.nanmedian(np.abs(dz)) == pytest.approx(6e-4, rel=0.05)
    assert demo_picture(out, tmp_path / "demo.png").exists()
