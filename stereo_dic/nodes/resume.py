"""A live node's reference state across restarts (``state_dir`` and ``resume``).

What ``stereo-dic process`` writes and resumes (the results bag, job.json, summary.json) is
``stereo_dic.record``; this module is the nodes' side: the reference state a restarted node
takes up (``stereo_dic.core.state``).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from stereo_dic.errors import InputError

# A node with the parameters ``state_dir`` (a folder; empty = off) and ``resume`` (bool)
# keeps its reference state in ``state_dir/<node name>`` (``stereo_dic.core.state``). The nodes
# call these functions with what they hold; nothing here reaches into a node.
#
#   tracker_node: ``load_tracker_reference`` at start (resume: the saved reference and warm
#   start, else the old state is forgotten), ``save_tracker_reference`` when it takes a
#   reference, ``save_tracker_progress`` after each frame (all on its worker thread).
#   stereo_node: ``load_stereo_reference`` (+ ``load_stereo_corrections``) at start,
#   ``save_stereo_reference`` after the reference pair is matched, ``save_stereo_corrections``
#   after a self-recalibration.

def state_dir_of(node) -> Path | None:
    """``state_dir/<node name>`` when the node keeps its state, else None."""
    root = node.params.get("state_dir", "")
    return Path(root) / node.get_name() if root else None


def reference_params(node) -> dict[str, Any]:
    """The parameters a reference depends on (read-only ones: the grid and the matching)."""
    keep = {}
    for spec in node.specs:
        if spec.read_only and spec.name not in ("resume", "state_dir"):
            value = node.params.get(spec.name)
            keep[spec.name] = list(value) if isinstance(value, tuple) else value
    return keep


def _saved_state(node):
    """The saved state to take up (resume), or None; without resume the old one is removed
    (a new test: an old reference must never be taken up later)."""
    from stereo_dic.core import state as st
    folder = state_dir_of(node)
    if folder is None:
        return None, None
    if not node.params.get("resume", False):
        st.clear_state(folder)
        return folder, None
    if not st.has_reference_state(folder):
        node.get_logger().info(f"no saved reference state in {folder} (a new test): the "
                               "reference is taken afresh")
        return folder, None
    return folder, st.load_reference_state(folder)


def load_tracker_reference(node):
    """Tracker start with resume: ``(saved state, progress or None)``, else None."""
    from stereo_dic.core import state as st
    folder, saved = _saved_state(node)
    if saved is None:
        return None
    st.check_compatible(saved, params=reference_params(node))
    node.get_logger().info(f"resumed the reference of {saved.reference_stamp_ns} from {folder}")
    return saved, st.load_progress(folder, saved)


def save_tracker_reference(node, session):
    """Tracker: save the reference just taken; returns the saved state (None: not kept)."""
    from stereo_dic.core import state as st
    folder = state_dir_of(node)
    if folder is None:
        return None
    tr = session.tracker
    now = tr.state()
    # the points' validity as given to the tracker, not its ``inside`` (which also holds the
    # texture test): given back, ``inside`` would narrow the texture statistics, and the
    # resumed tracker would converge ~1e-8 px elsewhere instead of exactly where it was
    given = np.ones(len(tr.points), bool) if now.valid is None else now.valid
    return st.save_reference_state(
        folder, left_image=now.reference_image, points=tr.points,
        grid_shape=session.tile_shape,
        valid=given, reference_stamp_ns=session.reference_ns, ids=session.ids,
        params=reference_params(node))




def save_tracker_progress(node, session) -> None:
    """Tracker: record the frame just published and the tracker's warm start. The state folder
    keeps the original reference only, so after a reference update (``reference_update``) the
    warm start, relative to the updated reference, is not kept: a resumed node starts from
    seeds against the original reference (correct, one slower frame)."""
    from stereo_dic.core import state as st
    folder = state_dir_of(node)
    if folder is None or session.saved is None:
        return
    # every frame: a resumed tracker goes on from exactly the last frame's warm start, as an
    # uninterrupted one (packed as bytes: about 3 ms at 7,500 points, core/state.py)
    now = session.tracker.state()
    st.save_progress(folder, session.saved, stamp_ns=session.last_ns,
                     frames_done=session.frames,
                     warm_start=now.warm_start if now.updated is None else None)


def load_stereo_reference(node, rig):
    """Stereo start: the saved reference pair (images, grid, seeds, calibration), or None.
    ``rig``: the calibration the node was given (checked against the saved one)."""
    folder, saved = _saved_state(node)
    if saved is None:
        return None
    from stereo_dic.core import state as st
    if not saved.stereo or saved.rig is None:
        raise InputError("the saved state holds no stereo reference (seeds and calibration); "
                         "start without resume")
    st.check_compatible(saved, params=reference_params(node), rig=rig)
    node.get_logger().info(f"resumed the reference pair {saved.reference_stamp_ns} from "
                           f"{folder}")
    return saved


def save_stereo_reference(node, *, left_image, right_image, left_px, right_px, valid,
                          grid_shape, stamp_ns: int, ids, rig):
    """Stereo: save the matched reference pair, its seeds and the calibration in use; returns
    the saved state (None: not kept)."""
    from stereo_dic.core import state as st
    folder = state_dir_of(node)
    if folder is None:
        return None
    return st.save_reference_state(
        folder, left_image=left_image, right_image=right_image, points=left_px,
        grid_shape=grid_shape, valid=valid, reference_stamp_ns=stamp_ns, right_points=right_px,
        right_valid=valid, ids=ids, rig=rig, params=reference_params(node))


def save_stereo_corrections(node, saved, corrections) -> None:
    """Stereo: record the self-recalibrations applied under the saved reference ``saved``."""
    from stereo_dic.core import state as st
    folder = state_dir_of(node)
    if folder is not None and saved is not None:
        st.save_corrections(folder, saved, corrections)


def load_stereo_corrections(node, saved) -> list:
    """Stereo resume: the self-recalibrations saved with the reference ``saved`` (in order)."""
    from stereo_dic.core import state as st
    folder = state_dir_of(node)
    corrections = st.load_corrections(folder, saved) if folder is not None else []
    if corrections:
        node.get_logger().warn(
            f"resumed {len(corrections)} self-recalibration(s) of the "
            f"{', '.join(side for side, _ in corrections)} camera from {folder}")
    return corrections
