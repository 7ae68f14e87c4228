"""`stereo-dic images-to-bag --left GLOB [--right GLOB] --out BAG`: image folders -> input bag.

TIFF, PNG or JPEG as lab cameras save them, 8 or 16 bit, grey or colour, sorted by file name;
frame i gets the stamp ``start + i / rate``. Both cameras must have the same number of images
of one size. ``--calibration DIR`` adds the camera_info topics.
"""
from __future__ import annotations

import argparse
import glob
from pathlib import Path

NS_PER_S = 1_000_000_000


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--left", required=True, help="glob of the left (or only) camera's images")
    parser.add_argument("--right", help="glob of the right camera's images")
    parser.add_argument("--rate", type=float, default=1.0, help="frames per second")
    parser.add_argument("--start", type=float, default=1.0, help="stamp of the first frame (s)")
    parser.add_argument("--calibration", help="folder with left.yaml and right.yaml to add as "
                        "camera_info")
    parser.add_argument("--namespace", default="/stereo")
    parser.add_argument("--out", required=True)


def sorted_files(pattern: str, what: str) -> list[Path]:
    from stereo_dic.errors import InputError
    files = sorted(Path(p) for p in glob.glob(pattern) if Path(p).is_file())
    if not files:
        raise InputError(f"no {what} image matches {pattern!r}")
    return files


def read_image(path: Path):
    """An image file as it is stored (8 or 16 bit; colour as BGR)."""
    import cv2
    import numpy as np

    from stereo_dic.errors import InputError
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"cannot read image {path} (not a TIFF/PNG/JPEG, or truncated)")
    if img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    if img.dtype not in (np.uint8, np.uint16):
        raise InputError(f"{path}: {img.dtype} images are not supported; save 8 or 16 bit")
    return img


def _encoding(img) -> str:
    import numpy as np
    if img.ndim == 2:
        return "mono8" if img.dtype == np.uint8 else "mono16"
    return "bgr8" if img.dtype == np.uint8 else "bgr16"


def run(args: argparse.Namespace) -> int:
    from stereo_dic.errors import InputError
    from stereo_dic.ros.bag import BagWriter
    from stereo_dic.ros.image import array_to_image

    if not args.rate > 0:
        raise InputError("--rate must be positive")
    cams = {"left": sorted_files(args.left, "left")}
    if args.right:
        cams["right"] = sorted_files(args.right, "right")
        if len(cams["right"]) != len(cams["left"]):
            raise InputError(f"{len(cams['left'])} left but {len(cams['right'])} right images; "
                             "both cameras need one image per frame")
    out = Path(args.out)
    if out.exists():
        raise InputError(f"{out} exists already; choose a new --out path")
    ns = args.namespace.rstrip("/")
    infos = _camera_infos(args.calibration) if args.calibration else None
    shape = None
    part = out.with_name(out.name + ".part")
    if part.exists():
        raise InputError(f"{part} exists (an interrupted run?); remove it first")
    with BagWriter(part) as writer:
        for i in range(len(cams["left"])):
            stamp = round((args.start + i / args.rate) * NS_PER_S)
            for side, files in cams.items():
                img = read_image(files[i])
                if shape is None:
                    shape = img.shape
                elif img.shape != shape:
                    raise InputError(f"{files[i]} is {img.shape}, the first image {shape}; "
                                     "every image must have the same size")
                msg = array_to_image(img, _encoding(img), stamp_ns=stamp,
                                     frame_id=f"{side}_camera_optical_frame")
                writer.write(f"{ns}/{side}/image_raw", msg, stamp)
                if infos is not None:
                    info = infos[side]
                    info.header.stamp = msg.header.stamp
                    writer.write(f"{ns}/{side}/camera_info", info, stamp)
    part.rename(out)
    print(f"wrote {len(cams['left'])} {'stereo pairs' if args.right else 'frames'} to {out}")
    return 0


def _camera_infos(directory: str) -> dict:
    from stereo_dic.ros.camera_info import load_calibration_dir, stereo_camera_infos
    left, right = stereo_camera_infos(load_calibration_dir(directory))
    return {"left": left, "right": right}
