"""Frame sources: a video file (anything cv2/FFmpeg decodes), a folder of images, or one image.

Every frame comes out as BGR uint8 [H, W, 3] at the source size, whatever the file held (grey,
4-channel, 16-bit, float). Problems the user can fix raise `InputError` with a one-line message;
a stream that breaks after some good frames yields those frames, then raises `StreamBrokenError`
naming the first bad source index.
"""
from __future__ import annotations

import math
import re
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from .errors import InputError

IMAGE_EXTENSIONS = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp",
                              ".ppm", ".pgm", ".pnm", ".pbm", ".jp2", ".exr", ".hdr"})


class StreamBrokenError(InputError):
    """A source stopped decoding before its end; `index` is the first bad source frame index."""

    def __init__(self, message: str, index: int, frames_ok: int) -> None:
        super().__init__(message)
        self.index = index
        self.frames_ok = frames_ok


@dataclass(frozen=True)
class SourceOptions:
    """Which frames to read: every `stride`-th source frame from `start_s` to `end_s` (seconds of a video),
    at most `max_frames` of them."""

    stride: int = 1
    max_frames: int | None = None
    start_s: float | None = None
    end_s: float | None = None

    def __post_init__(self) -> None:
        """InputError (one line) for a stride or frame cap under 1, or --start / --end not finite seconds
        (--start >= 0, --end > 0 and after --start): checked before any folder is made."""
        if self.stride < 1:
            raise InputError(f"stride must be >= 1 (got {self.stride})")
        if self.max_frames is not None and self.max_frames < 1:
            raise InputError(f"max-frames must be >= 1 (got {self.max_frames})")
        start, end = self.start_s, self.end_s
        if (start is not None and not (math.isfinite(start) and start >= 0)) or \
                (end is not None and not (math.isfinite(end) and end > 0)):
            raise InputError("--start must be >= 0 and --end > 0 seconds, both finite")
        if start is not None and end is not None and end <= start:
            raise InputError(f"--end ({end:g} s) must come after --start ({start:g} s)")


@dataclass(frozen=True)
class Frame:
    """One decoded frame: source index, time stamp (seconds, None for stills), BGR uint8 [H, W, 3]."""

    index: int
    time_s: float | None
    image: np.ndarray
    name: str


def natural_key(name: str) -> list[object]:
    """Sort key that orders 'f2' before 'f10' (digit runs compare as integers)."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def as_frame(image: object, what: str) -> np.ndarray:
    """A user's image array as BGR uint8 [H, W, 3] (`to_bgr_uint8`); InputError naming `what` if it is none."""
    if not isinstance(image, np.ndarray) or image.ndim not in (2, 3) or image.size == 0:
        raise InputError(f"{what} must be an image array [H, W, 3] (BGR uint8)")
    return to_bgr_uint8(image)


def to_bgr_uint8(image: np.ndarray) -> np.ndarray:
    """Convert a decoded image (grey, grey+alpha, BGR, BGRA; uint8/uint16/float) to BGR uint8 [H, W, 3]."""
    if image.dtype == np.uint16:
        image = (image.astype(np.float32) / 257.0 + 0.5).astype(np.uint8)
    elif image.dtype.kind == "f":
        finite = np.nan_to_num(image.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
        scale = 255.0 if finite.size and float(finite.max()) <= 1.0 else 1.0
        image = np.clip(finite * scale + 0.5, 0, 255).astype(np.uint8)
    elif image.dtype != np.uint8:
        image = np.clip(image, 0, 255).astype(np.uint8)
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    channels = image.shape[2]
    if channels == 1:
        return cv2.cvtColor(image[:, :, 0], cv2.COLOR_GRAY2BGR)
    if channels == 2:
        return cv2.cvtColor(np.ascontiguousarray(image[:, :, 0]), cv2.COLOR_GRAY2BGR)
    if channels == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    return np.ascontiguousarray(image[:, :, :3])


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PNG_END = b"IEND\xaeB`\x82"          # the IEND chunk's type and its CRC (it has no data, so the CRC is fixed)


def read_image(path: Path) -> np.ndarray | None:
    """Decode one image file to BGR uint8 [H, W, 3]; None if cv2 cannot decode it."""
    data = np.fromfile(str(path), dtype=np.uint8) if path.is_file() else None
    if data is None or data.size == 0:
        return None
    if data[:8].tobytes() == PNG_SIGNATURE and PNG_END not in data.tobytes():
        return None      # a truncated PNG (no IEND chunk): libpng would print its complaint on stderr
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    return None if image is None else to_bgr_uint8(image)


def _png_size(head: bytes) -> tuple[int, int] | None:
    """(height, width) from a PNG header, or None."""
    if len(head) >= 24 and head[:8] == PNG_SIGNATURE and head[12:16] == b"IHDR":
        width, height = struct.unpack(">II", head[16:24])
        return height, width
    return None


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(height, width) from the first SOF marker of a JPEG, or None."""
    if data[:2] != b"\xff\xd8":
        return None
    pos = 2
    while pos + 9 <= len(data):
        if data[pos] != 0xFF:
            return None
        marker = data[pos + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            pos += 2
            continue
        length = struct.unpack(">H", data[pos + 2:pos + 4])[0]
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            height, width = struct.unpack(">HH", data[pos + 5:pos + 9])
            return height, width
        pos += 2 + length
    return None


def probe_image_size(path: Path) -> tuple[int, int] | None:
    """(height, width) read from a PNG/JPEG header without decoding; None for other formats."""
    with open(path, "rb") as f:
        head = f.read(65536)
    return _png_size(head) or _jpeg_size(head)


class ImageFolderSource:
    """Frames from the images of one folder, in natural order; all must share one size."""

    kind = "folder"

    def __init__(self, folder: Path, opts: SourceOptions) -> None:
        self.path = folder
        self.opts = opts
        self.files = sorted((p for p in folder.iterdir()
                             if p.is_file() and not p.name.startswith(".")
                             and p.suffix.lower() in IMAGE_EXTENSIONS),
                            key=lambda p: natural_key(p.name))
        if not self.files:
            hint = ""
            if (folder / "image_02" / "data").is_dir():       # a KITTI raw drive: its frames are two levels down
                hint = (f"; a KITTI raw drive: pass {folder / 'image_02' / 'data'} and its camera with "
                        f"--intrinsics fx,fy,cx,cy (P_rect_02)")
            raise InputError(f"{folder}: folder holds no images ({', '.join(sorted(IMAGE_EXTENSIONS))}){hint}")
        self.fps: float | None = None
        self.size = self._check_sizes()

    def _check_sizes(self) -> tuple[int, int]:
        """Source size (height, width) in pixels; InputError if the folder mixes sizes."""
        first = read_image(self.files[0])
        if first is None:
            raise InputError(f"{self.files[0]}: cannot decode image")
        size = first.shape[:2]
        for path in self.files[1:]:
            other = probe_image_size(path)
            if other is not None and other != size:
                raise InputError(f"{self.path}: mixed image sizes ({self.files[0].name} is "
                                 f"{size[1]}x{size[0]}, {path.name} is {other[1]}x{other[0]})")
        return size

    def frame_count(self) -> int | None:
        """Number of frames this source will yield after stride and max_frames."""
        return _count_after(len(self.files), self.opts)

    def __iter__(self) -> Iterator[Frame]:
        yielded = 0
        for index in range(0, len(self.files), self.opts.stride):
            if self.opts.max_frames is not None and yielded >= self.opts.max_frames:
                return
            path = self.files[index]
            image = read_image(path)
            if image is None:
                raise StreamBrokenError(f"{path}: cannot decode image (source frame {index}); "
                                        f"{yielded} good frames before it", index, yielded)
            if image.shape[:2] != self.size:
                raise InputError(f"{self.path}: mixed image sizes ({self.files[0].name} is "
                                 f"{self.size[1]}x{self.size[0]}, {path.name} is "
                                 f"{image.shape[1]}x{image.shape[0]})")
            yielded += 1
            yield Frame(index=index, time_s=None, image=image, name=path.name)


class SingleImageSource:
    """One still image as a one-frame source."""

    kind = "image"

    def __init__(self, path: Path, opts: SourceOptions) -> None:
        self.path = path
        self.opts = opts
        self.image = read_image(path)
        if self.image is None:
            raise InputError(f"{path}: cannot decode image")
        self.fps: float | None = None
        self.size = self.image.shape[:2]

    def frame_count(self) -> int | None:
        """One frame (zero if max_frames is 0)."""
        return _count_after(1, self.opts)

    def __iter__(self) -> Iterator[Frame]:
        if self.opts.max_frames is None or self.opts.max_frames > 0:
            yield Frame(index=0, time_s=None, image=self.image, name=self.path.name)


# FFmpeg's "tty" demuxer decodes any text file as a video of rendered characters (codec "ansi")
TEXT_CODECS = ("ansi", "tty")


def _looks_like_text(path: Path) -> bool:
    """Whether a file's first 4 KiB are printable text (no video container starts so)."""
    with open(path, "rb") as f:
        head = f.read(4096)
    return bool(head) and all(b in b"\t\n\r\f" or 32 <= b < 127 for b in head)


class VideoSource:
    """Frames of a video file decoded by cv2 (FFmpeg); time stamps from the container."""

    kind = "video"

    def __init__(self, path: Path, opts: SourceOptions) -> None:
        self.path = path
        self.opts = opts
        cap = self._open()
        try:
            codec = int(cap.get(cv2.CAP_PROP_FOURCC)).to_bytes(4, "little").decode("latin-1").strip("\x00 ")
            if codec.lower() in TEXT_CODECS or _looks_like_text(path):
                raise InputError(f"{path}: a text file, not a video (FFmpeg would render its characters as frames)")
            ok, first = cap.read()
            if not ok or first is None:
                raise InputError(f"{path}: video has no decodable frames")
            self.size = first.shape[:2]
            fps = cap.get(cv2.CAP_PROP_FPS)
            self.fps: float | None = float(fps) if fps and fps > 0 and np.isfinite(fps) else None
            count = cap.get(cv2.CAP_PROP_FRAME_COUNT)
            self.declared_frames: int | None = int(count) if count and count > 0 else None
        finally:
            cap.release()

    def _open(self) -> cv2.VideoCapture:
        """Open the file with cv2; InputError if it is not a video cv2 can read."""
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            cap.release()
            raise InputError(f"{self.path}: not a video or image that OpenCV/FFmpeg can decode")
        return cap

    def frame_range(self) -> tuple[int, int | None]:
        """Source frame indices [first, stop) from --start/--end (seconds x fps); stop None = to the end."""
        fps = self.fps or 0.0
        first = int(round(self.opts.start_s * fps)) if self.opts.start_s is not None else 0
        stop = int(round(self.opts.end_s * fps)) if self.opts.end_s is not None else None
        if self.declared_frames is not None:
            stop = self.declared_frames if stop is None else min(stop, self.declared_frames)
        return first, stop

    def frame_count(self) -> int | None:
        """Frames this source should yield after start/end, stride and max_frames (None if unknown)."""
        first, stop = self.frame_range()
        if stop is None:
            return self.opts.max_frames
        return _count_after(max(0, stop - first), self.opts)

    def _time_s(self, cap: cv2.VideoCapture, index: int) -> float | None:
        """Time stamp of the frame just read, seconds (container clock, else index / fps)."""
        msec = cap.get(cv2.CAP_PROP_POS_MSEC)
        if index == 0 or (msec and msec > 0):
            return float(msec) / 1000.0
        return index / self.fps if self.fps else None

    def __iter__(self) -> Iterator[Frame]:
        cap = self._open()
        try:
            yield from self._frames(cap)
        finally:
            cap.release()

    def _frames(self, cap: cv2.VideoCapture) -> Iterator[Frame]:
        """Decode, skipping by stride with grab(); StreamBrokenError if the stream ends early."""
        index, yielded = 0, 0
        first, stop = self.frame_range()
        while self.opts.max_frames is None or yielded < self.opts.max_frames:
            if stop is not None and index >= stop:
                return
            if index < first or (index - first) % self.opts.stride:
                ok = cap.grab()
                image = None
            else:
                ok, image = cap.read()
            if not ok:
                self._check_end(index, yielded)
                return
            if image is not None:
                if image.shape[:2] != self.size:
                    raise StreamBrokenError(f"{self.path}: frame {index} changes size; "
                                            f"{yielded} good frames before it", index, yielded)
                yield Frame(index=index, time_s=self._time_s(cap, index),
                            image=to_bgr_uint8(image), name=f"{index:06d}")
                yielded += 1
            index += 1

    def _check_end(self, index: int, yielded: int) -> None:
        """Raise StreamBrokenError if decoding stopped before the frame count the container declares."""
        if self.declared_frames is not None and index < self.declared_frames:
            raise StreamBrokenError(
                f"{self.path}: stream broke at source frame {index} of {self.declared_frames}; "
                f"{yielded} good frames before it", index, yielded)


FrameSource = VideoSource | ImageFolderSource | SingleImageSource


def first_frame(source: FrameSource) -> int:
    """The source frame index a run starts at (--start x fps for a video; 0 otherwise)."""
    return source.frame_range()[0] if isinstance(source, VideoSource) else 0


def _count_after(total: int, opts: SourceOptions) -> int:
    """Frames left of `total` after taking every stride-th and capping at max_frames."""
    count = (total + opts.stride - 1) // opts.stride
    return count if opts.max_frames is None else min(count, opts.max_frames)


def open_source(path: str | Path, opts: SourceOptions | None = None) -> FrameSource:
    """Open a video file, an image folder or one image as a frame source (InputError if unusable)."""
    opts = opts or SourceOptions()          # its own checks ran when it was made
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file or folder")
    timed = opts.start_s is not None or opts.end_s is not None
    if path.is_dir() or path.suffix.lower() in IMAGE_EXTENSIONS:
        if timed:
            raise InputError(f"{path}: --start/--end need a video (image frames carry no time stamps)")
        if path.is_dir():
            return ImageFolderSource(path, opts)
    if path.stat().st_size == 0:
        raise InputError(f"{path}: file is empty")
    if path.suffix.lower() in IMAGE_EXTENSIONS:
        return SingleImageSource(path, opts)
    source = VideoSource(path, opts)
    if timed and source.fps is None:
        raise InputError(f"{path}: --start/--end need the video's frame rate, which the file does not declare")
    first, _ = source.frame_range()
    if opts.start_s is not None and source.declared_frames is not None and first >= source.declared_frames:
        raise InputError(f"{path}: --start {opts.start_s:g} s is past the end of the video "
                         f"({source.declared_frames / source.fps:.1f} s, {source.declared_frames} frames)")
    return source
