"""The command line's shared parts: flags checked before any work, refusals in one line.

Every script a user runs (``python -m reference``, ``benchmarks/*.py``) parses its flags with
:class:`ArgumentParser` and the ``type=`` checks below, so that a wrong flag is refused at once,
before the minutes a script may spend building a face, as one line on stderr::

    error: --controls: expected an integer > 0, got '-3'

with exit status 2 (argparse's status for a usage error, and the command line's for a refusal).
The body then runs through :func:`run` (a script) or :func:`call` (``python -m reference``),
which give the library's refusals (:class:`~reference.errors.FaceKitError`), a file system
error and a missing optional extra the same one line and status.

A check that depends on another flag (a rig file needed only without ``--model``, names known
only once the rig is chosen) is made right after parsing with :meth:`ArgumentParser.check`, the
same ``type=`` callable, and still before any work.  Each ``type=`` callable raises
:class:`argparse.ArgumentTypeError` with a message that says what was expected and what came;
argparse and :class:`ArgumentParser` put the flag's name in front of it.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
from pathlib import Path

from .errors import FaceKitError, InputError

__all__ = ["ArgumentParser", "call", "run", "one_line", "check", "positive_int", "nonnegative_int",
           "positive_float", "nonnegative_float", "grid_columns", "image_size", "names", "listed",
           "existing_file", "writable_output", "writable_folder", "REFUSED"]

REFUSED = (FaceKitError, OSError, ImportError)  # a refusal, a file system error, a missing extra


class ArgumentParser(argparse.ArgumentParser):
    """argparse's parser whose refusals are one line, ``error: --flag: what was wrong``, on stderr
    and exit status 2 (argparse prints its usage first, and ``argument`` before the flag).  Its
    sub-commands' parsers are of this class too (argparse makes them of the parent's class)."""

    def error(self, message: str):
        text = " ".join(str(message).split())
        if text.startswith("argument "):
            text = text[len("argument "):]
        print(f"error: {text}", file=sys.stderr)
        raise SystemExit(2)

    def check(self, flag: str, value, kind):
        """``kind(value)`` for a flag checked after parsing (one that matters only with another
        flag); a refusal (:class:`argparse.ArgumentTypeError` or
        :class:`~reference.errors.InputError`) ends the script as a bad flag does."""
        try:
            return kind(value)
        except (argparse.ArgumentTypeError, InputError) as err:
            self.error(f"{flag}: {err}")


def check(flag: str, value, kind):
    """``kind(value)`` with a refusal as an :class:`~reference.errors.InputError` naming ``flag``
    (for a caller that reports refusals itself, as ``python -m reference`` does)."""
    try:
        return kind(value)
    except argparse.ArgumentTypeError as err:
        raise InputError(f"{flag}: {err}") from None


def one_line(err: BaseException) -> str:
    """An error's message on one line (an ``OSError`` with its file)."""
    if isinstance(err, OSError) and err.filename:
        return f"{err.strerror or err} ({err.filename})"
    return " ".join(str(err).split()) or type(err).__name__


def call(fn, *args):
    """``fn(*args)``, or 2 after one line ``error: ...`` on stderr when it raises one of
    :data:`REFUSED`, or 130 (the shell's status for Ctrl-C) after ``interrupted``."""
    try:
        return fn(*args)
    except REFUSED as err:
        print(f"error: {one_line(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


def run(main, argv=None) -> None:
    """A script's entry: ``main(argv)`` (``sys.argv[1:]`` when None) through :func:`call`, then
    exit with its status (an int it returns, else 0: the benchmarks return their rows)."""
    status = call(main, sys.argv[1:] if argv is None else argv)
    sys.exit(status if isinstance(status, int) and not isinstance(status, bool) else 0)


# ----------------------------------------------------------------------------- numbers
def _integer(value, low: int, what: str) -> int:
    try:
        number = int(str(value).strip())
    except ValueError:
        number = None
    if number is None or number < low:
        raise argparse.ArgumentTypeError(f"expected {what}, got {value!r}")
    return number


def positive_int(value) -> int:
    """A count: an integer ``> 0``."""
    return _integer(value, 1, "an integer > 0")


def nonnegative_int(value) -> int:
    """A count that may be 0 (which the flag's help says means none, or all)."""
    return _integer(value, 0, "an integer >= 0")


def _real(value, allow_zero: bool) -> float:
    try:
        number = float(str(value).strip())
    except ValueError:
        number = math.nan
    if not math.isfinite(number) or number < 0 or (number == 0 and not allow_zero):
        raise argparse.ArgumentTypeError(f"expected a finite number {'>= 0' if allow_zero else '> 0'}, got {value!r}")
    return number


def positive_float(value) -> float:
    """A finite real number ``> 0`` (a stiffness, a thickness, a tolerance, a step)."""
    return _real(value, allow_zero=False)


def nonnegative_float(value) -> float:
    """A finite real number ``>= 0``."""
    return _real(value, allow_zero=True)


def grid_columns(value) -> int:
    """The stylised face's grid columns: odd and at least 15 (``data_small.make_face``'s rule)."""
    try:
        number = int(str(value).strip())
    except ValueError:
        number = None
    if number is None or number < 15 or number % 2 == 0:
        raise argparse.ArgumentTypeError(f"expected an odd number of grid columns >= 15, got {value!r}")
    return number


def image_size(value) -> tuple[int, int]:
    """``WIDTHxHEIGHT`` in pixels, each ``> 0``, as ``(width, height)``."""
    parts = str(value).lower().split("x")
    try:
        size = tuple(int(p) for p in parts)
    except ValueError:
        size = ()
    if len(size) != 2 or min(size) < 1:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT in pixels (such as 1920x1080), got {value!r}")
    return size


# ----------------------------------------------------------------------------- lists and names
def listed(kind):
    """A ``type=`` for a comma-separated list of ``kind`` (at least one; empty items skipped)."""

    def parse(value) -> list:
        items = [s.strip() for s in str(value).split(",") if s.strip()]
        if not items:
            raise argparse.ArgumentTypeError(f"expected a comma-separated list, got {value!r}")
        return [kind(s) for s in items]

    parse.__name__ = f"list of {getattr(kind, '__name__', 'values')}"
    return parse


def names(known):
    """A ``type=`` for a comma-separated list of names, each one of ``known`` (in its order of
    the list given; at least one)."""
    known = [str(k) for k in known]

    def parse(value) -> list[str]:
        given = [s.strip() for s in str(value).split(",") if s.strip()]
        unknown = [s for s in given if s not in known]
        if unknown or not given:
            raise argparse.ArgumentTypeError(f"{'unknown ' + ', '.join(unknown) if unknown else 'no name given'} "
                                             f"(known: {', '.join(known)})")
        return given

    parse.__name__ = "names"
    return parse


# ----------------------------------------------------------------------------- files and folders
def existing_file(value) -> Path:
    """A file that exists and can be read."""
    path = Path(value)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{path} is a folder, not a file")
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"no file at {path}")
    if not os.access(path, os.R_OK):
        raise argparse.ArgumentTypeError(f"cannot read {path} (permission denied)")
    return path


def _probe(folder: Path) -> None:
    """Create and remove a file in ``folder``: the one sure test that it can be written (a
    read-only mount, a folder of another user, a full disk's quota)."""
    try:
        fd, name = tempfile.mkstemp(prefix=".reference-write-test-", dir=folder)
        os.close(fd)
        os.unlink(name)
    except OSError as err:
        raise argparse.ArgumentTypeError(f"cannot write into {folder} ({err.strerror or err})") from None


def writable_output(value) -> Path:
    """An output file's name: its folder exists and a file can be written there (tested by
    writing one), and the name is not a folder's."""
    path = Path(value)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{path} is a folder; expected a file name")
    folder = path.parent
    if not folder.is_dir():
        raise argparse.ArgumentTypeError(f"{folder} is not a folder" if folder.exists() else
                                         f"no folder {folder} to write {path.name} into")
    _probe(folder)
    return path


def writable_folder(value) -> Path:
    """An output folder: made (with its parents) if missing, and a file can be written there."""
    folder = Path(value)
    if folder.exists() and not folder.is_dir():
        raise argparse.ArgumentTypeError(f"{folder} exists and is not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise argparse.ArgumentTypeError(f"cannot write into {folder} ({err.strerror or err})") from None
    _probe(folder)
    return folder
