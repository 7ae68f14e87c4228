"""`stereo-dic images-to-bag --left GLOB [--right GLOB] --out BAG`: image folders -> input bag.

``stereo-dic process FOLDER`` uses the same conversion for a folder of images (see
``image_folder_cameras``).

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


IMAGE_SUFFIXES = (".tif", ".tiff", ".png", ".jpg", ".jpeg")


def image_folder_cameras(folder: Path) -> dict[str, list[Path]] | None:
    """The image files of a folder as lab cameras save them, or None if it holds none:
    ``left/`` and ``right/`` sub-folders are a stereo sequence, images in the folder itself
    one camera's (a 2D job). Sorted by name."""
    def images(d: Path) -> list[Path]:
        return sorted(f for f in d.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES)

    if not folder.is_dir():
        return None
    if (folder / "left").is_dir() and (folder / "right").is_dir():
        cams = {"left": images(folder / "left"), "right": images(folder / "right")}
        return cams if cams["left"] else None
    files = images(folder)
    return {"left": files} if files else None


def run(args: argparse.Namespace) -> int:
    from stereo_dic.errors import InputError

    if not args.rate > 0:
        raise InputError("--rate must be positive")
    cams = {"left": sorted_files(args.left, "left")}
    if args.right:
        cams["right"] = sorted_files(args.right, "right")
    out = Path(args.out)
    if out.exists():
        raise InputError(f"{out} exists already; choose a new --out path")
    infos = _camera_infos(args.calibration) if args.calibration else None
    write_image_bag(cams, out, rate=args.rate, start=args.start, infos=infos,
                    namespace=args.namespace)
    print(f"wrote {len(cams['left'])} {'stereo pairs' if args.right else 'frames'} to {out}")
    return 0


def write_image_bag(cams: dict[str, list[Path]], out: Path, *, rate: float = 1.0,
                    start: float = 1.0, infos: dict | None = None,
                    namespace: str = "/stereo") -> None:
    """Image files per camera -> the input bag ``out`` (written as ``out.part``, renamed at the
    end, so an interrupted conversion never looks complete)."""
    from stereo_dic.errors import InputError
    from stereo_dic.ros.bag import BagWriter
    from stereo_dic.ros.image import array_to_image

    if "right" in cams and len(cams["right"]) != len(cams["left"]):
        raise InputError(f"{len(cams['left'])} left but {len(cams['right'])} right images; "
                         "both cameras need one image per frame")
    ns = namespace.rstrip("/")
    shape = None
    part = out.with_name(out.name + ".part")
    if part.exists():
        raise InputError(f"{part} exists (an interrupted run?); remove it first")
    with BagWriter(part) as writer:
        for i in range(len(cams["left"])):
            stamp = round((start + i / rate) * NS_PER_S)
            for side, files in cams.items():
                img = read_image(files[i])
                if shape is None:
                    shape = img.shape
                elif img.shape != shape:
                    raise InputError(f"{files[i]} is {img.shape}, the first image {shape}; "
                                     "every image must have the same size")
                # encoding from the array: mono8/mono16, colour as read_image gives it bgr8/bgr16
                msg = array_to_image(img, stamp_ns=stamp, frame_id=f"{side}_camera_optical_frame")
                writer.write(f"{ns}/{side}/image_raw", msg, stamp)
                if infos is not None:
                    info = infos[side]
                    info.header.stamp = msg.header.stamp
                    writer.write(f"{ns}/{side}/camera_info", info, stamp)
    part.rename(out)


def _camera_infos(directory: str) -> dict:
    from stereo_dic.ros.camera_info import load_calibration_dir, stereo_camera_infos
    left, right = stereo_camera_infos(load_calibration_dir(directory))
    return {"left": left, "right": right}
