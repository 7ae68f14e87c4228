"""The reference state of a test, saved to a state directory so a restarted node resumes it.

A test's reference (reference images, points of interest, stereo seeds, the calibration in use
and the parameters that shaped them) must survive a crash: a restarted tracker that silently
took a new reference would measure displacements from the wrong state. Layout::

    STATE_DIR/CURRENT              {"format", "version", "dir", "fingerprint"} - the pointer
    STATE_DIR/ref-<fp16>/manifest.json   version, stamp, grid, params, rig, sha256 per file
    STATE_DIR/ref-<fp16>/left.png        (uint8 / uint16 images; float images as .npy)
    STATE_DIR/ref-<fp16>/right.png
    STATE_DIR/ref-<fp16>/points.npz      points, valid, ids, right_points, right_valid
    STATE_DIR/ref-<fp16>/calibration/left.yaml, right.yaml   (camera_calibration_parsers)
    STATE_DIR/progress.json        last frame done + its displacement (optional warm start)
    STATE_DIR/corrections.json     self-recalibrations applied since (side, rotation), in order

Writes are atomic: the new ``ref-*`` folder is complete (and fsynced) before ``CURRENT`` is
replaced by a rename, so a crash at any moment leaves the old state or the new one, never a
mix. Loading checks the format version and every file's hash; the fingerprint (a hash of the
contents) identifies the reference, so ``check_compatible`` can refuse to resume a state with
other parameters or another calibration. Images are stored losslessly, so a resumed tracker
holds exactly the same reference as the original one.
"""
from __future__ import annotations

import base64
import hashlib
import io
import json
import math
import shutil
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from stereo_dic.core.calibration.calibration_io import save_calibration_dir
from stereo_dic.core.files import sync_folder, sync_tree, write_atomic
from stereo_dic.core.stereo.camera import StereoRig, same_rig
from stereo_dic.errors import InputError

FORMAT = "stereo_dic.reference_state"
VERSION = 1
CURRENT = "CURRENT"
MANIFEST = "manifest.json"
PROGRESS = "progress.json"
CORRECTIONS = "corrections.json"
_ARRAYS = "points.npz"


@dataclass(frozen=True)
class ReferenceState:
    """Everything a node needs to take up a test where it stopped.

    ``points`` (N, 2) left reference pixels, row-major over ``grid_shape``; ``valid`` (N,);
    ``ids`` (N,) point ids in the full grid. ``right_points`` / ``right_valid``: the stereo
    seeds (the left points matched into ``right_image``), None for a 2D job. ``params``: the
    parameters that define the reference (JSON types). ``fingerprint``: set by save / load.
    """

    left_image: np.ndarray
    points: np.ndarray
    grid_shape: tuple[int, int]
    valid: np.ndarray
    reference_stamp_ns: int
    right_image: np.ndarray | None = None
    right_points: np.ndarray | None = None
    right_valid: np.ndarray | None = None
    ids: np.ndarray | None = None
    rig: StereoRig | None = None
    params: Mapping[str, Any] = field(default_factory=dict)
    fingerprint: str = ""

    @property
    def stereo(self) -> bool:
        return self.right_image is not None


@dataclass(frozen=True)
class Progress:
    """The last frame done under a reference and its displacement (a warm start on resume)."""

    fingerprint: str
    stamp_ns: int
    frames_done: int
    displacement: np.ndarray | None = None  # (N, 2) left; NaN where not tracked
    right_displacement: np.ndarray | None = None
    warm_start: np.ndarray | None = None  # (N, k) the tracker's own next-frame guess


# ---------------------------------------------------------------- saving

def save_reference_state(state_dir: str | Path, *, left_image: np.ndarray, points: np.ndarray,
                         grid_shape: tuple[int, int], valid: np.ndarray,
                         reference_stamp_ns: int, right_image: np.ndarray | None = None,
                         right_points: np.ndarray | None = None,
                         right_valid: np.ndarray | None = None, ids: np.ndarray | None = None,
                         rig: StereoRig | None = None,
                         params: Mapping[str, Any] | None = None) -> ReferenceState:
    """Write the reference state atomically into ``state_dir``; returns it with its fingerprint.

    An earlier state in the same folder is replaced (and its progress file removed), only once
    the new one is complete on disk.
    """
    state = _validated(ReferenceState(
        left_image=np.asarray(left_image), points=np.asarray(points, dtype=np.float64),
        grid_shape=(int(grid_shape[0]), int(grid_shape[1])),
        valid=np.asarray(valid, dtype=bool).ravel(), reference_stamp_ns=int(reference_stamp_ns),
        right_image=None if right_image is None else np.asarray(right_image),
        right_points=None if right_points is None else np.asarray(right_points, np.float64),
        right_valid=None if right_valid is None else np.asarray(right_valid, bool).ravel(),
        ids=None if ids is None else np.asarray(ids, dtype=np.int64).ravel(), rig=rig,
        params=_json_params(params or {})), "the state to save")
    root = Path(state_dir)
    root.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".ref-", suffix=".part", dir=root))
    try:
        files = _write_contents(staging, state)
        fingerprint = _fingerprint(files, state)
        manifest = {"format": FORMAT, "version": VERSION, "fingerprint": fingerprint,
                    "reference_stamp_ns": state.reference_stamp_ns,
                    "grid_shape": list(state.grid_shape), "points": int(len(state.points)),
                    "stereo": state.stereo, "params": dict(state.params),
                    "rig": None if rig is None else _rig_dict(rig), "files": files}
        write_atomic(staging / MANIFEST, json.dumps(manifest, indent=1, sort_keys=True))
        sync_tree(staging)
        final = root / f"ref-{fingerprint[:16]}"
        if final.exists():
            shutil.rmtree(final)  # the same content saved again (or a leftover of a crash)
        staging.rename(final)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    for name in (PROGRESS, CORRECTIONS):  # they belong to the previous reference
        (root / name).unlink(missing_ok=True)
    write_atomic(root / CURRENT, json.dumps({"format": FORMAT, "version": VERSION,
                                              "dir": final.name, "fingerprint": fingerprint}))
    sync_folder(root)
    _remove_leftovers(root, keep=final.name)  # the previous ref-* folder too
    return replace(state, fingerprint=fingerprint)


def save_progress(state_dir: str | Path, state: ReferenceState, *, stamp_ns: int,
                  frames_done: int, displacement: np.ndarray | None = None,
                  right_displacement: np.ndarray | None = None,
                  warm_start: np.ndarray | None = None) -> None:
    """Record the last frame done (atomically); cheap enough to call every frame.

    ``warm_start`` (N, k): whatever the tracker guesses the next frame from (floats are
    written with repr precision, so a resumed tracker starts from exactly the same guess)."""
    n = len(state.points)
    doc: dict[str, Any] = {"format": FORMAT, "version": VERSION,
                           "fingerprint": state.fingerprint, "stamp_ns": int(stamp_ns),
                           "frames_done": int(frames_done)}
    for key, d, cols in (("displacement", displacement, 2),
                         ("right_displacement", right_displacement, 2),
                         ("warm_start", warm_start, -1)):
        if d is not None:
            doc[key] = _packed(np.asarray(d, dtype=np.float64).reshape(n, cols))
    # no fsync: progress is a hint (a lost update only costs a cold start), and it is written
    # every frame
    write_atomic(Path(state_dir) / PROGRESS, json.dumps(doc), durable=False)


def save_corrections(state_dir: str | Path, state: ReferenceState,
                     corrections: Sequence[tuple[str, np.ndarray]]) -> None:
    """Record the self-recalibrations applied under ``state`` (all of them, in order; durable:
    unlike progress, a lost correction would make a resumed node measure with the wrong rig)."""
    doc = {"format": FORMAT, "version": VERSION, "fingerprint": state.fingerprint,
           "corrections": [{"side": side, "rotation": np.asarray(R, np.float64).tolist()}
                           for side, R in corrections]}
    write_atomic(Path(state_dir) / CORRECTIONS, json.dumps(doc))


def load_corrections(state_dir: str | Path,
                     state: ReferenceState) -> list[tuple[str, np.ndarray]]:
    """The self-recalibrations saved under ``state`` ([] when none); InputError when the file
    is unreadable (resuming without them would triangulate with the rig before the bump)."""
    path = Path(state_dir) / CORRECTIONS
    if not path.is_file():
        return []
    hint = f"delete {path} to resume with the calibration as given, or start a new test"
    doc = _read_json(path, hint)
    _check_format(doc, path, hint)
    if doc.get("fingerprint") != state.fingerprint:
        return []  # written under another reference (a crash between the two writes)
    out = []
    try:
        for c in doc["corrections"]:
            R = np.array(c["rotation"], dtype=np.float64).reshape(3, 3)
            if c["side"] not in ("left", "right") or not np.allclose(R @ R.T, np.eye(3),
                                                                     atol=1e-9):
                raise ValueError(f"not a camera rotation: {c}")
            out.append((str(c["side"]), R))
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(f"{path} is corrupt ({e}); {hint}") from None
    return out


def clear_state(state_dir: str | Path) -> None:
    """Forget the saved state (a new test starts): removes only what this module wrote."""
    root = Path(state_dir)
    for name in (CURRENT, PROGRESS, CORRECTIONS):
        (root / name).unlink(missing_ok=True)
    if root.is_dir():
        _remove_leftovers(root, keep="")


# ---------------------------------------------------------------- loading

def has_reference_state(state_dir: str | Path) -> bool:
    """True when ``state_dir`` holds a saved state (it may still be corrupt: load to check)."""
    return (Path(state_dir) / CURRENT).is_file()


def load_reference_state(state_dir: str | Path) -> ReferenceState:
    """The saved state, verified; InputError saying what is wrong and what to do otherwise."""
    root = Path(state_dir)
    hint = (f"delete {root} (or set resume: false) to start a new test, or restore the "
            "state folder from a backup")
    if not (root / CURRENT).is_file():
        raise InputError(f"no reference state in {root} (no {CURRENT} file); "
                         "nothing to resume - start without resume to take a new reference")
    pointer = _read_json(root / CURRENT, hint)
    _check_format(pointer, root / CURRENT, hint)
    folder = root / str(pointer.get("dir", ""))
    if not pointer.get("dir") or "/" in str(pointer["dir"]) or not folder.is_dir():
        raise InputError(f"reference state {root} is corrupt: {CURRENT} names a missing "
                         f"folder {pointer.get('dir')!r}; {hint}")
    manifest = _read_json(folder / MANIFEST, hint)
    _check_format(manifest, folder / MANIFEST, hint)
    if manifest.get("fingerprint") != pointer.get("fingerprint"):
        raise InputError(f"reference state {root} is corrupt: the manifest's fingerprint "
                         f"differs from {CURRENT}; {hint}")
    files = manifest.get("files")
    if not isinstance(files, dict) or "left" not in files or "arrays" not in files:
        raise InputError(f"reference state {root} is corrupt: the manifest lists no files; "
                         f"{hint}")
    for rel, digest in _file_digests(files).items():
        path = folder / rel
        if not path.is_file():
            raise InputError(f"reference state {root} is corrupt: {rel} is missing; {hint}")
        if _sha256(path) != digest:
            raise InputError(f"reference state {root} is corrupt: {rel} does not match its "
                             f"hash (changed or truncated); {hint}")
    try:
        state = _assemble(folder, manifest)
    except (KeyError, TypeError, ValueError, OSError) as exc:
        raise InputError(f"reference state {root} is corrupt: {exc}; {hint}") from None
    recomputed = _fingerprint(files, state)
    if recomputed != manifest["fingerprint"]:
        raise InputError(f"reference state {root} is corrupt: its fingerprint does not match "
                         f"its contents; {hint}")
    return _validated(replace(state, fingerprint=recomputed), f"reference state {root}")


def load_progress(state_dir: str | Path, state: ReferenceState) -> Progress | None:
    """The progress of ``state`` (None when there is none or it belongs to another reference)."""
    path = Path(state_dir) / PROGRESS
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text(encoding="utf8"))
        if doc.get("fingerprint") != state.fingerprint:
            return None
        n = len(state.points)
        arrays = {}
        for key in ("displacement", "right_displacement", "warm_start"):
            if key in doc:
                arrays[key] = _unpacked(doc[key]).reshape(n, 2 if key != "warm_start" else -1)
        return Progress(state.fingerprint, int(doc["stamp_ns"]), int(doc["frames_done"]),
                        arrays.get("displacement"), arrays.get("right_displacement"),
                        arrays.get("warm_start"))
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None  # progress is a hint; the reference is what must be right


def check_compatible(state: ReferenceState, *, params: Mapping[str, Any] | None = None,
                     rig: StereoRig | None = None,
                     image_shape: tuple[int, int] | None = None) -> None:
    """InputError when a saved state does not belong to the test being resumed.

    ``params``: the parameters now in force (only the keys saved with the state are compared);
    ``rig``: the calibration now in use; ``image_shape``: the cameras' current image size.
    """
    problems = []
    if params is not None:
        now = _json_params(params)
        for key, saved in state.params.items():
            if key in now and not _same_value(now[key], saved):
                problems.append(f"parameter {key} is {now[key]!r}, the state has {saved!r}")
    if rig is not None and state.rig is not None and not same_rig(rig, state.rig):
        problems.append("the calibration differs from the one the reference was taken with")
    if image_shape is not None and tuple(image_shape) != state.left_image.shape[:2]:
        problems.append(f"images are {tuple(image_shape)}, the reference is "
                        f"{state.left_image.shape[:2]}")
    if problems:
        raise InputError(f"the saved reference state does not match this test: "
                         f"{'; '.join(problems)}; start without resume (a new reference) or "
                         "restore the original settings")


# ---------------------------------------------------------------- internals

def _validated(s: ReferenceState, what: str) -> ReferenceState:
    def bad(reason: str) -> InputError:
        return InputError(f"{what}: {reason}")
    for name, img in (("left_image", s.left_image), ("right_image", s.right_image)):
        if img is None:
            continue
        if img.ndim != 2 or img.size == 0:
            raise bad(f"{name} must be a non-empty 2D grey image, got shape {img.shape}")
        if img.dtype not in (np.uint8, np.uint16, np.float32, np.float64):
            raise bad(f"{name} has dtype {img.dtype}; use uint8, uint16 or float32")
    rows, cols = s.grid_shape
    n = rows * cols
    if rows < 1 or cols < 1 or s.points.shape != (n, 2):
        raise bad(f"points {s.points.shape} do not fill the grid {s.grid_shape}")
    if s.valid.shape != (n,):
        raise bad(f"valid has {s.valid.size} entries for {n} points")
    if s.ids is not None and s.ids.shape != (n,):
        raise bad(f"ids has {s.ids.size} entries for {n} points")
    stereo_parts = (s.right_image is None, s.right_points is None, s.right_valid is None)
    if len(set(stereo_parts)) != 1:
        raise bad("a stereo state needs right_image, right_points and right_valid together")
    if s.right_points is not None:
        if s.right_points.shape != (n, 2) or s.right_valid.shape != (n,):
            raise bad(f"right points {s.right_points.shape} do not match {n} left points")
    if s.rig is not None:
        sizes = (s.rig.left.height, s.rig.left.width)
        if sizes != s.left_image.shape:
            raise bad(f"the left image is {s.left_image.shape}, the calibration says {sizes}")
    return s


def _image_file(img: np.ndarray, stem: str) -> tuple[str, bytes]:
    if img.dtype in (np.uint8, np.uint16):
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(img))
        if not ok:
            raise InputError(f"OpenCV cannot encode the {stem} reference image as PNG")
        return f"{stem}.png", buf.tobytes()
    bio = io.BytesIO()
    np.save(bio, np.ascontiguousarray(img), allow_pickle=False)
    return f"{stem}.npy", bio.getvalue()


def _write_contents(folder: Path, s: ReferenceState) -> dict[str, str]:
    """Write every content file; returns {role: relative path} (hashes go to the manifest)."""
    files: dict[str, str] = {}
    for role, img in (("left", s.left_image), ("right", s.right_image)):
        if img is not None:
            name, data = _image_file(img, role)
            (folder / name).write_bytes(data)
            files[role] = name
    arrays = {"points": s.points, "valid": s.valid}
    if s.ids is not None:
        arrays["ids"] = s.ids
    if s.right_points is not None:
        arrays["right_points"] = s.right_points
        arrays["right_valid"] = s.right_valid
    bio = io.BytesIO()
    np.savez(bio, **arrays)
    (folder / _ARRAYS).write_bytes(bio.getvalue())
    files["arrays"] = _ARRAYS
    if s.rig is not None:
        # ROS camera_calibration_parsers files, for people and ROS tools (the exact numbers
        # the state is loaded from are in the manifest)
        save_calibration_dir(folder / "calibration", s.rig)
        files["calibration_left"] = "calibration/left.yaml"
        files["calibration_right"] = "calibration/right.yaml"
    return {role: f"{rel}:{_sha256(folder / rel)}" for role, rel in files.items()}


def _file_digests(files: Mapping[str, str]) -> dict[str, str]:
    out = {}
    for role, entry in files.items():
        rel, _, digest = str(entry).rpartition(":")
        if not rel or ".." in Path(rel).parts or Path(rel).is_absolute():
            raise InputError(f"reference state manifest: bad file entry {role}={entry!r}")
        out[rel] = digest
    return out


def _assemble(folder: Path, m: Mapping[str, Any]) -> ReferenceState:
    rels = {role: entry.rpartition(":")[0] for role, entry in m["files"].items()}
    left = _read_image(folder / rels["left"])
    right = _read_image(folder / rels["right"]) if "right" in rels else None
    with np.load(folder / rels["arrays"], allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    rig = None if m.get("rig") is None else StereoRig.from_dict(_rig_from_json(m["rig"]))
    return ReferenceState(
        left_image=left, points=arrays["points"].astype(np.float64),
        grid_shape=(int(m["grid_shape"][0]), int(m["grid_shape"][1])),
        valid=arrays["valid"].astype(bool), reference_stamp_ns=int(m["reference_stamp_ns"]),
        right_image=right, right_points=arrays.get("right_points"),
        right_valid=None if "right_valid" not in arrays else arrays["right_valid"].astype(bool),
        ids=arrays.get("ids"), rig=rig, params=dict(m.get("params") or {}))


def _read_image(path: Path) -> np.ndarray:
    if path.suffix == ".npy":
        return np.load(path, allow_pickle=False)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{path.name} is not a readable PNG")
    return img


def _fingerprint(files: Mapping[str, str], s: ReferenceState) -> str:
    h = hashlib.sha256()
    for role in sorted(files):
        h.update(f"{role}={files[role]};".encode())
    h.update(json.dumps({"stamp": s.reference_stamp_ns, "grid": list(s.grid_shape),
                         "params": dict(s.params),
                         "rig": None if s.rig is None else _rig_dict(s.rig)},
                        sort_keys=True).encode())
    return h.hexdigest()


def _rig_dict(rig: StereoRig) -> dict:
    return json.loads(json.dumps(rig.to_dict(), default=_jsonable))


def _rig_from_json(d: Mapping) -> dict:
    return {side: {k: (np.array(v, dtype=np.float64) if isinstance(v, list) else v)
                   for k, v in cam.items()} for side, cam in d.items()}


def _jsonable(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def _json_params(params: Mapping[str, Any]) -> dict[str, Any]:
    try:
        return json.loads(json.dumps(dict(params), default=_jsonable, sort_keys=True))
    except (TypeError, ValueError) as exc:
        raise InputError(f"reference state parameters must be plain values: {exc}") from None


def _same_value(a: Any, b: Any) -> bool:
    if isinstance(a, float | int) and isinstance(b, float | int) and not isinstance(a, bool):
        return math.isclose(float(a), float(b), rel_tol=1e-12, abs_tol=0.0)
    return a == b


def _packed(a: np.ndarray) -> dict[str, Any]:
    """An array as exact little-endian float64 bytes in base64: a resumed tracker starts from
    bit for bit the same guess, and a 7,500-point warm start packs in well under a millisecond
    (a JSON list of floats took 40-80 ms, too slow to write every frame)."""
    data = np.ascontiguousarray(a, dtype="<f8")
    return {"shape": list(data.shape), "float64_base64": base64.b64encode(data.tobytes()).decode()}


def _unpacked(value: Any) -> np.ndarray:
    """``_packed``'s array, or a list of rows with None for NaN (the earlier format)."""
    if isinstance(value, dict):
        raw = base64.b64decode(value["float64_base64"], validate=True)
        return np.frombuffer(raw, dtype="<f8").reshape(value["shape"]).astype(np.float64)
    return np.array([[np.nan if x is None else x for x in row] for row in value],
                    dtype=np.float64)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _read_json(path: Path, hint: str) -> dict:
    try:
        doc = json.loads(path.read_text(encoding="utf8"))
    except OSError as exc:
        raise InputError(f"cannot read {path}: {exc.strerror or exc}; {hint}") from None
    except ValueError:
        raise InputError(f"reference state file {path} is corrupt (not JSON); {hint}") from None
    if not isinstance(doc, dict):
        raise InputError(f"reference state file {path} is corrupt (not a JSON object); {hint}")
    return doc


def _check_format(doc: Mapping, path: Path, hint: str) -> None:
    if doc.get("format") != FORMAT:
        raise InputError(f"{path} is not a stereo_dic reference state; {hint}")
    if doc.get("version") != VERSION:
        raise InputError(f"{path} has state format version {doc.get('version')!r}, this "
                         f"stereo_dic reads version {VERSION}; resume with the version that "
                         f"wrote it, or {hint}")


def _remove_leftovers(root: Path, *, keep: str) -> None:
    """Staging folders of interrupted saves and reference folders nothing points to."""
    for p in root.glob(".ref-*.part"):
        shutil.rmtree(p, ignore_errors=True)
    for p in root.glob("ref-*"):
        if p.name != keep:
            shutil.rmtree(p, ignore_errors=True)
    for p in root.glob("*.tmp"):
        p.unlink(missing_ok=True)
