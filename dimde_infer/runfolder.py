"""The output folder of one dimde-infer run: ownership, lock, input fingerprint, resume bookkeeping.

A folder is a run's own once its marker `run.json` (with a random `run_id`) is written, which happens
before any output. Files are deleted only when a run's own records name them (the run files and the
per-frame outputs `<kind>/NNNNNN.<ext>` of a folder that holds run.json), never through a symbolic
link and never outside `--out`. A folder that holds anything else is refused, as is an `--out` that
contains the input. An exclusive lock (`.dimde.lock`, flock) is held for the life of a run; the kernel
drops it when the process dies, so a lock file left by a killed run is simply taken over.
"""
from __future__ import annotations

import fcntl
import hashlib
import json
import os
import re
import uuid
from pathlib import Path
from typing import Any, Iterator

from .atomic import atomic_write_text
from .errors import DimdeError

RUN_FILES = ("frames.jsonl", "summary.json", "run.json", "preview.mp4")
LOCK_NAME = ".dimde.lock"
PER_FRAME_DIRS = {"depth": ".png", "npy": ".npy", "color": ".png", "mask": ".png", "overlay": ".png",
                  "ply": ".ply"}
_OUTPUT = re.compile(r"^\d{6}\.(png|npy|ply)$")
# temp files of an atomic write that was killed (dimde_infer.atomic: .NAME.XXXX.tmp...)
_TMP = re.compile(r"^\.(\d{6}\.(png|npy|ply)|" + "|".join(re.escape(n) for n in RUN_FILES) + r")\..*\.tmp")
_HEAD_BYTES = 1 << 20


def frame_path(out_dir: Path, kind: str, index: int) -> Path:
    """Path of one per-frame output: DIR/<kind>/NNNNNN<ext> (index = source frame index)."""
    return out_dir / kind / f"{index:06d}{PER_FRAME_DIRS[kind]}"


def new_run_id() -> str:
    """A random run id (32 hex digits) for run.json."""
    return uuid.uuid4().hex


def fingerprint(path: str | Path) -> dict[str, Any]:
    """What identifies an input: a file's size, mtime and the SHA-256 of its first MiB; a folder's image
    names and sizes (hashed) and its first file's head."""
    p = Path(path)
    try:
        if p.is_dir():
            files = sorted(f for f in p.iterdir() if f.is_file() and not f.name.startswith("."))
            listing = "\n".join(f"{f.name}\t{f.stat().st_size}" for f in files).encode()
            head = _head_sha(files[0]) if files else None
            return {"kind": "folder", "files": len(files), "listing_sha256": hashlib.sha256(listing).hexdigest(),
                    "first_head_sha256": head}
        st = p.stat()
        return {"kind": "file", "size": st.st_size, "mtime_ns": st.st_mtime_ns, "head_sha256": _head_sha(p)}
    except OSError as exc:
        raise DimdeError(f"{path}: cannot read input ({exc.strerror or type(exc).__name__})") from None


def _head_sha(path: Path) -> str:
    """SHA-256 of the first MiB of a file."""
    with open(path, "rb") as f:
        return hashlib.sha256(f.read(_HEAD_BYTES)).hexdigest()


def same_input(old: dict[str, Any] | None, new: dict[str, Any]) -> bool:
    """Whether two fingerprints name the same input (a file's mtime may change on a copy: size and head decide)."""
    if not isinstance(old, dict) or old.get("kind") != new.get("kind"):
        return False
    keys = ("size", "head_sha256") if new["kind"] == "file" else ("files", "listing_sha256", "first_head_sha256")
    return all(old.get(k) == new.get(k) for k in keys)


def _is_within(child: Path, parent: Path) -> bool:
    """Whether resolved `child` is `parent` or lies below it."""
    try:
        child.relative_to(parent)
        return True
    except ValueError:
        return False


def check_out_dir(out_dir: Path, input_path: str | Path | None) -> None:
    """Refuse an --out that is a file, a symbolic link, has linked output folders, or holds the input."""
    if out_dir.is_symlink():
        raise DimdeError(f"--out {out_dir} is a symbolic link; give the real folder")
    if out_dir.exists() and not out_dir.is_dir():
        raise DimdeError(f"--out {out_dir} is a file, not a folder")
    for name in list(PER_FRAME_DIRS) + list(RUN_FILES) + [LOCK_NAME]:
        p = out_dir / name
        if p.is_symlink():
            raise DimdeError(f"{p} is a symbolic link; refusing to write or delete through it")
        if name in PER_FRAME_DIRS and p.exists() and not p.is_dir():
            raise DimdeError(f"{p} is a file where dimde-infer writes a folder; choose another --out")
    if input_path is not None:
        src = Path(input_path).resolve()
        if _is_within(src, out_dir.resolve()):
            raise DimdeError(f"the input {input_path} lies inside --out {out_dir}; choose an --out outside it")


def foreign_files(out_dir: Path, owned: bool) -> list[Path]:
    """Files in out_dir that no dimde-infer run wrote (owned: the folder holds run.json, so per-frame
    outputs and run files are its own; otherwise everything but the lock is foreign)."""
    found: list[Path] = []
    if not out_dir.is_dir():
        return found
    for p in sorted(out_dir.iterdir()):
        if p.name == LOCK_NAME or (owned and _TMP.match(p.name)):
            continue
        if owned and p.name in RUN_FILES and p.is_file():
            continue
        if owned and p.name in PER_FRAME_DIRS and p.is_dir():
            found += [q for q in sorted(p.iterdir())
                      if not (q.is_file() and not q.is_symlink() and (_OUTPUT.match(q.name) or _TMP.match(q.name))
                              and q.suffix == PER_FRAME_DIRS[p.name])]
            continue
        if not owned and p.name in PER_FRAME_DIRS and p.is_dir() and not any(p.iterdir()):
            continue
        found.append(p)
    return found


def remove_outputs(out_dir: Path, everything: bool) -> None:
    """Delete temp files of a killed write; with everything=True also the run's own outputs and run files.
    Only regular files (never links) directly in out_dir or its per-frame folders are touched."""
    for folder in [out_dir] + [out_dir / kind for kind in PER_FRAME_DIRS]:
        if not folder.is_dir() or folder.is_symlink():
            continue
        for p in folder.iterdir():
            if p.is_symlink() or not p.is_file():
                continue
            output = everything and folder != out_dir and _OUTPUT.match(p.name)
            if output or _TMP.match(p.name):
                p.unlink()
    if everything:
        for name in RUN_FILES:
            p = out_dir / name
            if p.is_file() and not p.is_symlink():
                p.unlink()


class RunLock:
    """Exclusive lock on an output folder for the life of a run (flock on DIR/.dimde.lock)."""

    def __init__(self, out_dir: Path) -> None:
        self.path = out_dir / LOCK_NAME
        self._fd: int | None = None

    def acquire(self) -> None:
        """Take the lock or raise DimdeError naming the run that holds it."""
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
        except OSError as exc:
            raise DimdeError(f"cannot lock {self.path} ({exc.strerror or type(exc).__name__})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.read(fd, 64).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise DimdeError(f"--out {self.path.parent} is in use by another dimde-infer run (pid {holder}); "
                             f"wait for it or choose another --out") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._fd = fd

    def release(self) -> None:
        """Drop the lock and its file (safe to call twice)."""
        if self._fd is None:
            return
        try:
            self.path.unlink(missing_ok=True)
        finally:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> "RunLock":
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def write_marker(out_dir: Path, run: dict[str, Any]) -> None:
    """Write run.json (the folder's ownership marker) atomically."""
    atomic_write_text(out_dir / "run.json", json.dumps(run, indent=2) + "\n")


def _differences(then: Any, now: Any, where: str = "") -> Iterator[str]:
    """Every setting that differs between two run.json values, in key order: 'key: then vs now'."""
    if isinstance(then, dict) and isinstance(now, dict):
        for k in sorted(set(then) | set(now)):
            if k not in then or k not in now:           # a setting one of the two versions did not have
                side = "absent in the folder" if k not in then else "absent now"
                yield f"{where}{k}: {side} (a run folder of another version: start a new folder)"
            elif then[k] != now[k]:
                yield from _differences(then[k], now[k], f"{where}{k}.")
        return
    if isinstance(then, list) and isinstance(now, list) and len(then) == len(now):
        for i, (a, b) in enumerate(zip(then, now)):   # e.g. intrinsics.K.0.0, not two whole matrices
            if a != b:
                yield from _differences(a, b, f"{where}{i}.")
        return
    shown = (lambda v: f"{v:.6g}" if isinstance(v, float) else repr(v))
    yield f"{where.rstrip('.') or 'value'}: {shown(then)} in the folder, {shown(now)} now"


def setting_difference(then: Any, now: Any, where: str = "", most: int = 3) -> str:
    """The settings that differ between two run.json values, at most `most` of them ('; '-joined, then
    'and N more'): a flag such as --motion-depth changes several recorded settings at once, and the
    first in key order alone can name one the user never typed."""
    found = list(_differences(then, now, where))
    text = "; ".join(found[:most])
    return text + (f"; and {len(found) - most} more" if len(found) > most else "")
