"""Shared CLI helpers: user errors become `error: <message>` + exit 2, Ctrl-C exits 130.

Usage in a click command::

    @click.command()
    @debug_option
    @handle_errors
    def main(..., debug: bool) -> None:
        ...

or, without the decorator, ``run_cli(lambda: do_work(...), debug)``.
This module never imports torch (the runtime CLIs import it).
"""
from __future__ import annotations

import functools
import os
import sys
from pathlib import Path
from typing import Any, Callable, TypeVar

import click

from dimde_infer.errors import DimdeError
from dimde_infer.imaging import parse_size  # noqa: F401 (the one parser, re-exported for the CLIs)

EXIT_USER_ERROR = 2
EXIT_INTERRUPTED = 130

F = TypeVar("F", bound=Callable[..., Any])


def error_line(exc: BaseException) -> str:
    """Return the one-line `error: <message>` text for an exception."""
    msg = " ".join(str(exc).split()) or type(exc).__name__
    return f"error: {msg}"


class Command(click.Command):
    """A click command whose usage errors (unknown option, bad value) are one line, `error: ...`, exit 2."""

    def main(self, args: Any = None, prog_name: str | None = None, complete_var: str | None = None,
             standalone_mode: bool = True, **extra: Any) -> Any:
        """click's main; in standalone mode usage errors print one line instead of usage + hint + error."""
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode, **extra)
        try:
            rv = super().main(args, prog_name, complete_var, False, **extra)
        except click.UsageError as exc:
            name = exc.ctx.command_path if exc.ctx is not None else (prog_name or self.name)
            msg = " ".join(exc.format_message().split())
            click.echo(f"error: {msg} (see {name} --help)", err=True)
            sys.exit(EXIT_USER_ERROR)
        except click.ClickException as exc:
            click.echo(f"error: {' '.join(exc.format_message().split())}", err=True)
            sys.exit(exc.exit_code)
        except click.Abort:
            click.echo("interrupted", err=True)
            sys.exit(EXIT_INTERRUPTED)
        sys.exit(rv if isinstance(rv, int) else 0)


COMMAND_SETTINGS: dict[str, Any] = {"cls": Command, "context_settings": {"help_option_names": ["-h", "--help"]}}


def run_cli(fn: Callable[[], Any], debug: bool = False) -> Any:
    """Call fn(); turn DimdeError and OSError into `error: <msg>` + exit 2 and Ctrl-C into exit 130.

    With debug=True exceptions are re-raised (full traceback).
    """
    try:
        return fn()
    except DimdeError as exc:
        if debug:
            raise
        click.echo(error_line(exc), err=True)
        sys.exit(EXIT_USER_ERROR)
    except OSError as exc:   # the file system said no (disk full, read-only, a folder where a file goes)
        if debug:
            raise
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        click.echo(f"error: {where}{exc.strerror or type(exc).__name__} (files already written are kept)", err=True)
        sys.exit(EXIT_USER_ERROR)
    except KeyboardInterrupt:
        if debug:
            raise
        click.echo("interrupted", err=True)
        sys.exit(EXIT_INTERRUPTED)


def quiet_native_logs(debug: bool) -> None:
    """Keep OpenCV's and FFmpeg's own complaints (a truncated video, an unreadable image) off stderr: the
    one-line error says what matters; with --debug, or a user's own OPENCV_LOG_LEVEL, they stay."""
    if debug:
        return
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")     # read when OpenCV opens its first capture
    if "OPENCV_LOG_LEVEL" not in os.environ:
        os.environ["OPENCV_LOG_LEVEL"] = "ERROR"
        try:
            import cv2                                          # already loaded by every command's library
        except ImportError:                                     # the command's own import says what is missing
            return
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)


def handle_errors(fn: F) -> F:
    """Decorator for a click callback: native library logs quieted, then run_cli with its `debug` keyword
    (default False)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        debug = bool(kwargs.get("debug", False))

        def body() -> Any:
            """The command, with native logs quieted first."""
            quiet_native_logs(debug)
            return fn(*args, **kwargs)

        return run_cli(body, debug)

    return wrapper  # type: ignore[return-value]


debug_option = click.option(
    "--debug", is_flag=True, default=False,
    help="Show full tracebacks instead of one-line errors.")
"""Click option `--debug` (a flag passed as the `debug` keyword); pair it with @handle_errors."""


def parse_floats(text: str, count: int, what: str) -> tuple[float, ...]:
    """Parse `a,b,c` into `count` floats; raise DimdeError naming `what` on bad text."""
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise DimdeError(f"bad {what} {text!r}: expected {count} comma-separated numbers") from None
    if len(vals) != count:
        raise DimdeError(f"bad {what} {text!r}: expected {count} comma-separated numbers")
    return vals


def check_output_file(path: str | None, option: str) -> None:
    """Refuse, before any work, an output FILE path that cannot be written: an existing folder, or a file
    whose folder does not exist (DimdeError naming the option)."""
    if path is None:
        return
    if not path.strip():
        raise DimdeError(f"{option} needs a file name, got an empty one")
    p = Path(path)
    if p.is_dir():
        raise DimdeError(f"{option} {path}: is a folder, not a file")
    if not p.parent.is_dir():
        raise DimdeError(f"{option} {path}: folder {p.parent} does not exist")


def mask_gap_for(mask_gap: int | None, motion_depth: bool, road_bound: bool, default: int) -> int:
    """The frame gap of the road-bounded flow-only masks' pair: --mask-gap, else `default` where those masks
    run and 1 on the other motion paths (so run.json records what ran); a gap > 1 given where it cannot
    apply is refused rather than run with 1 and recorded (DimdeError naming the options)."""
    if mask_gap is None:
        return default if road_bound and not motion_depth else 1
    if mask_gap > 1 and motion_depth:
        raise DimdeError("--mask-gap applies to the flow-only masks; it does not combine with --motion-depth")
    if mask_gap > 1 and not road_bound:
        raise DimdeError("--mask-gap applies to the road-bounded flow-only masks; it does not combine with "
                         "--no-road-bound")
    return mask_gap


def parse_save(text: str | None) -> tuple[str, ...]:
    """`npy,color,...` -> tuple of output kinds (dimde-infer's --save); DimdeError naming an unknown kind."""
    from dimde_infer.pipeline import SAVE_KINDS     # here, so the commands that write no video stay light

    if not text:
        return ()
    kinds = tuple(dict.fromkeys(k.strip().lower() for k in text.split(",") if k.strip()))
    bad = [k for k in kinds if k not in SAVE_KINDS]
    if bad:
        raise DimdeError(f"unknown --save kind(s) {', '.join(bad)} (choose from {', '.join(SAVE_KINDS)})")
    return kinds
