"""A synthetic bag re-recorded the way real rigs and recorders write theirs.

``re_record(src, dst, ...)`` copies a stereo bag (``write_scenario``, ``make-bag``) and changes
what a real recording differs in: free-running cameras (the right stamps ``right_offsets_ms``
after the left ones, cycled over the pairs; the right camera_info follows its image), and
image_transport's ``image_raw/compressed`` (sensor_msgs/CompressedImage, ``png``, ``tiff`` or
``jpeg`` at ``jpeg_quality``) instead of raw images. The pixels and the truth stay the same,
so any difference in the results is the recording's.
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

#: right-camera offsets (ms) of two free-running 10 Hz cameras as measured on a rig (0.5-4 ms)
FREE_RUNNING_OFFSETS_MS = (0.6, 3.9, 1.2, 0.5, 2.8, 4.0, 1.7, 3.1, 0.9, 2.2, 3.6)


def re_record(src: str | Path, dst: str | Path, *,
              right_offsets_ms: Sequence[float] | None = None,
              compression: str | None = None, jpeg_quality: int = 95,
              storage: str = "sqlite3") -> Path:
    """Copy ``src`` to ``dst`` as a free-running and/or compressing recorder writes it."""
    from stereo_dic.ros.bag import BagWriter, read_messages
    from stereo_dic.ros.image import compress_image, ns_to_stamp, stamp_to_ns

    stamps: dict[str, list[int]] = {}
    with BagWriter(dst, storage=storage) as writer:
        for topic, t, msg in read_messages(src):
            camera = topic.rsplit("/", 1)[0]
            if right_offsets_ms and "/right/" in topic:
                seen = stamps.setdefault(topic, [])
                seen.append(t)
                offset = right_offsets_ms[(len(seen) - 1) % len(right_offsets_ms)]
                t = t + round(offset * 1e6)
                msg.header.stamp = ns_to_stamp(stamp_to_ns(msg.header.stamp) +
                                               round(offset * 1e6))
            if compression and topic.endswith("/image_raw"):
                msg = compress_image(msg, compression, jpeg_quality=jpeg_quality)
                topic = f"{camera}/image_raw/compressed"
            writer.write(topic, msg, t)
    return Path(dst)
