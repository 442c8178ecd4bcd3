"""Frame sources for the reconstruction job: a folder, a glob, a list of image files, or a video (PyAV).

`open_source(spec, start=, stride=, max_frames=, mode=)` checks every input before any work (image headers and
sizes, the video's first frame) and returns a `FrameSource`: `len()` frames of one fixed `[H, W]` (multiples of
14), yielded lazily as `[H, W, 3]` float32 in [0, 1]. Mixed image sizes get one target shape chosen up front, as
upstream's `load_and_preprocess_images` does for a batch (each image preprocessed, then padded white to the
largest). Errors name the file and the command-line flag (`--start`, `--stride`, `--max-frames`, `--mode`).
`as_frames(x)` lets `stream()` take `load_images` output, a path, or a list of paths as well as `[H, W, 3]` frames.
"""
from __future__ import annotations

import dataclasses
import glob
import os
import warnings
from typing import Iterable, Iterator, Sequence

import numpy as np

from stac_jax.io import IMAGE_EXTS, PATCH, TARGET, _pad_to, _target_size, _to_rgb, list_images, \
    preprocess_frame, preprocess_pil

VIDEO_EXTS = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")
GLOB_CHARS = "*?["


class InputError(ValueError):
    """Bad input (a path, a file's content or a frame-selection flag); the message names the file and flag."""


@dataclasses.dataclass(frozen=True)
class FrameSource:
    """A checked, lazily read sequence of frames of one shape."""

    kind: str  # "images" | "video"
    files: tuple[str, ...]  # the image files (already selected), or (video path,)
    frame_ids: tuple[int, ...]  # the selected indices into the folder listing / the video's frames
    height: int  # H of every yielded frame (a multiple of 14)
    width: int
    mode: str  # crop | pad
    uniform: bool  # True: every input has the same size (per-frame preprocessing, as a Session does)

    def __len__(self) -> int:
        return len(self.frame_ids)

    def describe(self) -> str:
        what = self.files[0] if self.kind == "video" else f"{len(self.files)} images"
        return f"{what}: {len(self)} frames of {self.height}x{self.width}"

    def iter_from(self, skip: int = 0) -> Iterator[np.ndarray]:
        """Frames `skip, skip+1, ...` as [H, W, 3] float32 in [0, 1]."""
        if self.kind == "video":
            yield from _video_frames(self, skip)
            return
        for path in self.files[skip:]:
            yield self._image(path)

    def __iter__(self) -> Iterator[np.ndarray]:
        return self.iter_from(0)

    def _image(self, path: str) -> np.ndarray:
        from PIL import Image

        try:
            with Image.open(path) as im:
                im.load()
                if self.uniform:
                    return self._fit(preprocess_frame(np.asarray(_to_rgb(im), np.uint8), self.mode), path)
                arr = preprocess_pil(im, self.mode)  # [3, h, w]
        except OSError as e:
            raise InputError(f"cannot read image {path}: {e}") from e
        return _pad_to(arr, self.height, self.width).transpose(1, 2, 0)

    def _fit(self, frame: np.ndarray, what: str) -> np.ndarray:
        if frame.shape[:2] != (self.height, self.width):  # a file changed since it was checked
            raise InputError(f"{what}: preprocessed to {frame.shape[:2]}, expected {(self.height, self.width)}")
        return frame


def _processed_size(width: int, height: int, mode: str) -> tuple[int, int]:
    """(H, W) a Session gives a frame of this size: as given if both are multiples of 14, else upstream's."""
    if width % PATCH == 0 and height % PATCH == 0:
        return height, width
    return _upstream_size(width, height, mode)


def _upstream_size(width: int, height: int, mode: str) -> tuple[int, int]:
    new_w, new_h = _target_size(width, height, mode, TARGET)
    if mode == "pad":
        return TARGET, TARGET
    return min(new_h, TARGET), new_w


def _select(n: int, start: int, stride: int, max_frames: int | None, what: str) -> range:
    if start < 0:
        raise InputError(f"--start must be >= 0, got {start}")
    if stride < 1:
        raise InputError(f"--stride must be >= 1, got {stride}")
    if max_frames is not None and max_frames < 1:
        raise InputError(f"--max-frames must be >= 1, got {max_frames}")
    if start >= n:
        raise InputError(f"--start {start} is past the end of {what} ({n} frames)")
    ids = range(start, n, stride)
    return ids[:max_frames] if max_frames is not None else ids


def _image_files(spec: str | Sequence[str]) -> tuple[list[str], str]:
    if not isinstance(spec, (str, os.PathLike)):
        files = [os.fspath(p) for p in spec]
        if not files:
            raise InputError("the input list of files is empty")
        return files, f"the {len(files)} listed files"
    spec = os.fspath(spec)
    if os.path.isdir(spec):
        try:
            return list_images(spec), spec
        except ValueError as e:
            raise InputError(str(e)) from None
    if any(c in spec for c in GLOB_CHARS) and not os.path.exists(spec):
        files = sorted(p for p in glob.glob(spec) if p.lower().endswith(IMAGE_EXTS) and os.path.isfile(p))
        if not files:
            raise InputError(f"the pattern {spec!r} matches no image files (png/jpg/jpeg/bmp/webp)")
        return files, f"the pattern {spec!r}"
    return [spec], spec


def _check_image(path: str) -> tuple[int, int]:
    """Open the header and verify the file's structure; returns (width, height)."""
    from PIL import Image

    if not os.path.exists(path):
        raise InputError(f"input not found: {path}")
    if not os.path.isfile(path):
        raise InputError(f"input is not a file: {path}")
    try:
        with Image.open(path) as im:
            size = im.size
            im.verify()
    except (OSError, SyntaxError) as e:  # PIL raises SyntaxError for some broken headers
        raise InputError(f"cannot read image {path}: {e}") from None
    return size


def open_source(spec, *, start: int = 0, stride: int = 1, max_frames: int | None = None,
                mode: str = "crop") -> FrameSource:
    """Resolve and check an input (folder, glob, file list, image or video file) before any work."""
    if mode not in ("crop", "pad"):
        raise InputError(f"--mode must be crop or pad, got {mode!r}")
    if isinstance(spec, (str, os.PathLike)) and os.fspath(spec).lower().endswith(VIDEO_EXTS):
        return _open_video(os.fspath(spec), start, stride, max_frames, mode)
    files, what = _image_files(spec)
    for f in files:
        if f.lower().endswith(VIDEO_EXTS):
            raise InputError(f"{f} is a video: give it alone as the input, not in a list of images")
    ids = _select(len(files), start, stride, max_frames, what)
    chosen = [files[i] for i in ids]
    sizes = [_check_image(f) for f in chosen]
    if len(set(sizes)) == 1:
        h, w = _processed_size(*sizes[0], mode)
        return FrameSource("images", tuple(chosen), tuple(ids), h, w, mode, True)
    processed = [_upstream_size(w, h, mode) for w, h in sizes]  # one batch shape, as upstream's loader
    h, w = max(s[0] for s in processed), max(s[1] for s in processed)
    return FrameSource("images", tuple(chosen), tuple(ids), h, w, mode, False)


# -- video ------------------------------------------------------------------------------------------------------


def _open_container(path: str):
    import av

    if not os.path.exists(path):
        raise InputError(f"input not found: {path}")
    try:
        container = av.open(path)
    except (av.error.FFmpegError, OSError) as e:
        raise InputError(f"cannot open video {path}: {e}") from None
    if not container.streams.video:
        container.close()
        raise InputError(f"{path} has no video stream")
    return container


def _count_frames(container) -> int:
    vs = container.streams.video[0]
    if vs.frames:
        return int(vs.frames)
    n = sum(1 for pkt in container.demux(vs) if pkt.size)  # no frame count in the header: count packets
    container.seek(0)
    return n


def _open_video(path: str, start: int, stride: int, max_frames: int | None, mode: str) -> FrameSource:
    import av

    container = _open_container(path)
    try:
        n = _count_frames(container)
        if n == 0:
            raise InputError(f"{path} has no frames")
        ids = _select(n, start, stride, max_frames, path)
        try:
            first = next(container.decode(video=0))
        except (av.error.FFmpegError, StopIteration) as e:
            raise InputError(f"cannot decode the first frame of {path}: {e}") from None
        h, w = _processed_size(first.width, first.height, mode)
    finally:
        container.close()
    return FrameSource("video", (path,), tuple(ids), h, w, mode, True)


def _video_frames(src: FrameSource, skip: int) -> Iterator[np.ndarray]:
    """Decode lazily; frames not selected are decoded and dropped (no seeking: exact indices)."""
    import av

    wanted = src.frame_ids[skip:]
    if not wanted:
        return
    path = src.files[0]
    container = _open_container(path)
    try:
        k = 0
        for i, frame in enumerate(container.decode(video=0)):
            if i < wanted[k]:
                continue
            rgb = frame.to_ndarray(format="rgb24")
            yield src._fit(preprocess_frame(rgb, src.mode), f"{path} frame {i}")
            k += 1
            if k == len(wanted):
                return
    except av.error.FFmpegError as e:
        raise InputError(f"cannot decode {path} after frame {wanted[k - 1] if k else 'start'}: {e}") from None
    finally:
        container.close()
    # the header's frame count can be a little off (variable frame rate, edit lists): say so and stop here
    warnings.warn(f"{path} ended after {k} of the {len(wanted)} selected frames its header announced; the "
                  f"reconstruction covers the {k} frames it has", stacklevel=2)


# -- what stream() accepts --------------------------------------------------------------------------------------


def as_frames(frames, mode: str = "crop") -> Iterable:
    """Normalise `stream()`'s input: a path or list of paths (opened with `open_source`), a `[N, 3, H, W]`
    array (`load_images` output) or `[N, H, W, 3]` array (iterated frame by frame); anything else is returned
    unchanged (an iterable of `[H, W, 3]` frames)."""
    if isinstance(frames, (str, os.PathLike)):
        return open_source(frames, mode=mode)
    if isinstance(frames, (list, tuple)) and frames and all(isinstance(f, (str, os.PathLike)) for f in frames):
        return open_source(list(frames), mode=mode)
    if isinstance(frames, np.ndarray) and frames.ndim == 4:
        if frames.shape[-1] == 3:
            return iter(frames)
        if frames.shape[1] == 3:
            return (f.transpose(1, 2, 0) for f in frames)
        raise ValueError(f"a frame array must be [N, H, W, 3] or [N, 3, H, W]; got shape {frames.shape}")
    return frames
