"""Clip files: uploaded by rollout workers, served to browsers with range requests.

The server names every file (experiment/trajectory id), so no client-supplied path ever
reaches the file system; a clip is written to a temporary name, synced, then renamed, so a
half-written clip is never served."""

from __future__ import annotations

import errno
import os
from pathlib import Path
from typing import BinaryIO

from cbrlhf.labeling.errors import ServiceError

# Leading bytes of the containers browsers play: MP4 ("ftyp" box) and WebM (EBML header).
VIDEO_TYPES = {"mp4": "video/mp4", "webm": "video/webm"}


def sniff(head: bytes) -> str | None:
    if len(head) >= 12 and head[4:8] == b"ftyp":
        return "mp4"
    if head[:4] == b"\x1a\x45\xdf\xa3":
        return "webm"
    return None


def store_clip(clip_dir: Path, experiment_id: int, trajectory_id: int, src: BinaryIO,
               max_bytes: int) -> tuple[str, str, int]:
    """Copy `src` into the clip directory; (relative name, media type, size)."""
    head = src.read(64)
    kind = sniff(head)
    if kind is None:
        raise ServiceError(415, "the upload is not a video: expected an MP4 (H.264) or WebM file")
    rel = f"{int(experiment_id)}/{int(trajectory_id)}.{kind}"
    final = clip_dir / rel
    tmp = final.with_name(final.name + f".{os.getpid()}.part")
    size = len(head)
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as out:
            out.write(head)
            while chunk := src.read(1 << 20):
                size += len(chunk)
                if size > max_bytes:
                    raise ServiceError(413, f"the clip is larger than the limit of {max_bytes} bytes")
                out.write(chunk)
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, final)
    except OSError as exc:
        if exc.errno == errno.ENOSPC:
            raise ServiceError(507, "no space left on the clip storage; the clip was not stored") from None
        raise ServiceError(503, f"the clip storage is not writable ({exc.strerror}); the clip "
                                f"was not stored") from None
    finally:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:  # the folder itself is the problem: there is no temporary file
            pass
    return rel, VIDEO_TYPES[kind], size


def clip_path(clip_dir: Path, rel: str) -> Path:
    path = (clip_dir / rel).resolve()
    if not path.is_relative_to(clip_dir.resolve()):  # defence in depth: names are ours
        raise ServiceError(404, "clip not found")
    if not path.is_file():
        raise ServiceError(404, "the clip file is missing from the clip storage")
    return path
