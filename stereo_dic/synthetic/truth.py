"""Ground truth of a synthetic bag: cameras, specimen, per-frame deformation, evaluators.

``truth.json`` (written beside every bag, see ``scenarios.write_scenario``) holds everything
needed to evaluate the truth anywhere, so tests need no renderer:

- ``cameras``: the TRUE calibration at the reference state (K, D, R, t in the specimen/world
  frame; also ``rig``: R, T, baseline from the left to the right optical frame), which is
  what the bag's camera_info topics carry;
- ``surface``: the specimen surface; ``frames``: per frame its stamp, the deformation
  (type and parameters), the poses the cameras actually had (they differ from the
  calibration after a camera bump) and the faults applied (blur, lighting);
- ``scenario`` and ``parameters``: how the bag was made.

Evaluators take LEFT reference pixels (N, 2) (frame 0, left camera) and return results in the
left optical frame (metres), strains in the specimen's material frame (x right, y up).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from stereo_dic.core.stereo.camera import CameraModel, StereoRig
from stereo_dic.errors import InputError
from stereo_dic.synthetic.deformation import Deformation, deformation_from_dict
from stereo_dic.synthetic.specimen import material_points
from stereo_dic.synthetic.surfaces import Surface, surface_from_dict

FORMAT = "stereo_dic.synthetic.truth/1"
TRUTH_FILE = "truth.json"
_STRAIN_STEP = 1e-5  # m: central differences of the current position (error ~1e-9)


@dataclass
class FrameTruth:
    """One stereo pair: its stamp, the deformation, the cameras as they really were."""

    index: int
    stamp_ns: int
    deformation: Deformation
    left: CameraModel
    right: CameraModel
    faults: dict = field(default_factory=dict)
    target_pose: dict | None = None  # calibration views: target -> world (R, t)

    def to_dict(self) -> dict:
        d = {"index": self.index, "stamp_ns": int(self.stamp_ns),
             "deformation": self.deformation.to_dict(),
             "cameras": {"left": self.left.to_dict(), "right": self.right.to_dict()},
             "faults": self.faults}
        if self.target_pose is not None:
            d["target_pose"] = self.target_pose
        return d


@dataclass
class GroundTruth:
    """What a synthetic bag really shows. ``rig`` is the true calibration (world = specimen
    frame); ``frames[k]`` describes stereo pair k (frame 0 is the reference state)."""

    scenario: str
    parameters: dict
    rig: StereoRig
    surface: Surface | None
    frames: list[FrameTruth] = field(default_factory=list)
    extra: dict = field(default_factory=dict)

    # -------------------------------------------------------------- serialisation
    def to_dict(self) -> dict:
        R, T = self.rig.R, self.rig.T
        return {
            "format": FORMAT, "scenario": self.scenario, "parameters": self.parameters,
            "frame_conventions": {
                "world": "specimen frame: x right, y up, z towards the cameras (metres)",
                "camera_pose": "X_cam = R X_world + t", "rig": "X_right = R X_left + T",
                "pixels": "(0, 0) is the centre of the top-left pixel"},
            "cameras": {"left": self.rig.left.to_dict(), "right": self.rig.right.to_dict()},
            "rig": {"R": R.tolist(), "T": T.tolist(), "baseline": self.rig.baseline},
            "surface": None if self.surface is None else self.surface.to_dict(),
            "frames": [f.to_dict() for f in self.frames],
            **self.extra,
        }

    def save(self, path: str | Path) -> Path:
        """Write truth.json (``path`` is the file, or a directory to put truth.json in)."""
        p = Path(path)
        p = p / TRUTH_FILE if p.is_dir() else p
        p.write_text(json.dumps(self.to_dict(), indent=1))
        return p

    @classmethod
    def from_dict(cls, d: dict) -> GroundTruth:
        if d.get("format") != FORMAT:
            raise InputError(f"not a synthetic ground truth file (format {d.get('format')!r})")
        rig = StereoRig.from_dict(d["cameras"])
        frames = [FrameTruth(f["index"], int(f["stamp_ns"]),
                             deformation_from_dict(f["deformation"]),
                             CameraModel.from_dict(f["cameras"]["left"]),
                             CameraModel.from_dict(f["cameras"]["right"]), f.get("faults", {}),
                             f.get("target_pose"))
                  for f in d.get("frames", [])]
        known = {"format", "scenario", "parameters", "frame_conventions", "cameras", "rig",
                 "surface", "frames"}
        surface = None if d.get("surface") is None else surface_from_dict(d["surface"])
        return cls(d["scenario"], d.get("parameters", {}), rig, surface, frames,
                   {k: v for k, v in d.items() if k not in known})

    # -------------------------------------------------------------- evaluators
    def _surface(self) -> Surface:
        if self.surface is None:
            raise InputError("this ground truth has no specimen surface (a calibration bag?)")
        return self.surface

    def material_points(self, left_px: np.ndarray) -> np.ndarray:
        """Material coordinates (N, 2) (m) seen at reference left pixels; NaN off the
        specimen."""
        px = np.asarray(left_px, dtype=np.float64).reshape(-1, 2)
        cam = self.frames[0].left if self.frames else self.rig.left
        n = cam.undistort_normalized(px)
        deformation = self.frames[0].deformation if self.frames else None
        X, Y, _ = material_points(cam, self._surface(), deformation, n[:, 0], n[:, 1])
        on = self._surface().contains(X, Y)
        return np.where(on[:, None], np.column_stack([X, Y]), np.nan)

    def _world_position(self, k: int, XY: np.ndarray) -> np.ndarray:
        X, Y = XY[:, 0], XY[:, 1]
        s = self._surface()
        P = np.column_stack(s.position(X, Y))
        return P + np.column_stack(self.frames[k].deformation.displacement_at(s, X, Y))

    def _to_left(self, P_world: np.ndarray) -> np.ndarray:
        return self.rig.left.to_camera(P_world)

    def reference_points(self, left_px: np.ndarray) -> np.ndarray:
        """3D reference positions (N, 3) in the left optical frame of the given pixels."""
        return self._to_left(self._world_position(0, self.material_points(left_px)))

    def displacement(self, k: int, left_px: np.ndarray) -> np.ndarray:
        """True 3D displacement (N, 3) from the reference at frame k, left optical frame."""
        XY = self.material_points(left_px)
        d = self._world_position(k, XY) - self._world_position(0, XY)
        return d @ self.rig.left.R.T

    def strain(self, k: int, left_px: np.ndarray) -> np.ndarray:
        """Green-Lagrange surface strain (N, 3) exx, eyy, exy (tensor shear) at frame k,
        relative to frame 0, in the material frame (x right, y up along the specimen)."""
        XY = self.material_points(left_px)
        h = _STRAIN_STEP

        def tangents(j):
            ax = (self._world_position(j, XY + [h, 0]) - self._world_position(j, XY - [h, 0]))
            ay = (self._world_position(j, XY + [0, h]) - self._world_position(j, XY - [0, h]))
            return ax / (2 * h), ay / (2 * h)

        a1, a2 = tangents(k)
        b1, b2 = tangents(0)
        # E = 1/2 (C_k - C_0) in the reference metric (orthonormal material coordinates)
        exx = 0.5 * (np.sum(a1 * a1, axis=1) - np.sum(b1 * b1, axis=1))
        eyy = 0.5 * (np.sum(a2 * a2, axis=1) - np.sum(b2 * b2, axis=1))
        exy = 0.5 * (np.sum(a1 * a2, axis=1) - np.sum(b1 * b2, axis=1))
        return np.column_stack([exx, eyy, exy])

    def pixels(self, k: int, left_px: np.ndarray, camera: str = "left") -> np.ndarray:
        """Where the material points of the reference left pixels appear at frame k in the
        image of ``camera`` ('left' or 'right'), with the cameras as they really were."""
        P = self._world_position(k, self.material_points(left_px))
        cam = self.frames[k].left if camera == "left" else self.frames[k].right
        return cam.project(P)


def load_truth(path: str | Path) -> GroundTruth:
    """Read a truth.json (a file, the bag directory holding it, or the bag path beside it)."""
    p = Path(path)
    for candidate in (p, p / TRUTH_FILE, p.with_name(p.name + ".truth.json")):
        if candidate.is_file():
            try:
                return GroundTruth.from_dict(json.loads(candidate.read_text()))
            except (KeyError, TypeError, ValueError) as err:
                raise InputError(f"{candidate} is not a valid ground truth file: {err}") from None
    raise InputError(f"no ground truth at {p}; make-bag writes it as BAG/truth.json")
