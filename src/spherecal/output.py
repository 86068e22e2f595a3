"""Writing outputs without losing anything: checked targets and atomic replacement.

Every file spherecal writes (calibrations, exports, calibrated CSVs, figures, reports, live
sessions) goes through this module:

* :func:`check_targets` runs **before anything is read or written**: each target's folder must
  exist and be writable, the target must not be a folder, not be one of the command's inputs and
  not be given twice; an optional ``check`` callable validates the format (by extension, say).
* :func:`atomic_open` / :func:`atomic_write` write into a temporary file beside the target
  (``.NAME.XXXXXXXX.part``, in the same folder so that the rename cannot cross file systems),
  flush it to disk and rename it over the target only once everything is written. An error, a
  full disk or Ctrl-C part-way leaves the target exactly as it was (an existing file unchanged,
  a new one absent) and removes the temporary file. With ``overwrite=False`` the rename refuses to
  replace an existing file (a hard link, which is atomic), for names that must never collide.
* A symbolic link is followed (the file it points to is replaced, the link kept); a target that
  is not a regular file (a terminal, ``/dev/null``, a pipe) is written directly, as there is
  nothing to replace.

Write failures become :class:`~spherecal.errors.InputError` (exit 2) naming the file, the
system's reason and what to do; any other exception inside the ``with`` block propagates
unchanged, after the temporary file has been removed.
"""

from __future__ import annotations

import errno
import json
import math
import os
import re
import secrets
import stat
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterable, Mapping

import numpy as np

from .errors import InputError

_ADVICE = {
    errno.ENOSPC: "free some disk space or write to another disk",
    errno.EDQUOT: "your disk quota is used up: free some space or write elsewhere",
    errno.EACCES: "choose a folder you may write to",
    errno.EPERM: "choose a folder you may write to",
    errno.EROFS: "the file system is read-only: write elsewhere",
    errno.ENAMETOOLONG: "choose a shorter file name",
    errno.EISDIR: "give a file name, not a folder",
    errno.ENOENT: "create the folder first or choose another path",
}


def write_error(path, exc: OSError, what: str = "-o") -> InputError:
    """An InputError for a failed write: the file, the system's reason, what to do."""
    reason = exc.strerror or exc.__class__.__name__
    advice = _ADVICE.get(exc.errno, "check the path and the disk")
    return InputError(f"{what} {path}: cannot write the file ({reason}); {advice}; nothing was written")


def _is_special(p: Path) -> bool:
    """True for an existing target that is not a regular file (terminal, /dev/null, pipe, socket)."""
    try:
        mode = os.stat(p).st_mode
    except OSError:
        return False
    return not stat.S_ISREG(mode) and not stat.S_ISDIR(mode)


def _real(path) -> Path:
    """The path a write really lands on (symbolic links followed, even dangling ones)."""
    return Path(os.path.realpath(os.fspath(path)))


def _same(a: Path, b) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return _real(a) == _real(b)


def is_device(path) -> bool:
    """True for a target written straight through rather than as a file: /dev/stdout, /dev/null, a pipe."""
    return _is_special(Path(path))


def check_target(path, *, what: str = "-o", inputs: Iterable = (), check: Callable | None = None) -> Path:
    """Validate one output target before anything is written; returns it as a Path.

    ``inputs`` are the files the command reads (a target equal to one of them is refused);
    ``check(path)`` may raise an InputError for a format it cannot write."""
    if path is None or str(path).strip() == "":
        raise InputError(f"{what}: expected a file name, found an empty one")
    if str(path).strip() == "-":  # the Unix shorthand for standard output: never a file named "-"
        raise InputError(f"{what} -: expected a file name; for standard output give {what} /dev/stdout")
    p = Path(path)
    if _is_special(p):  # /dev/stdout, /dev/null, a pipe: written straight through
        if not os.access(p, os.W_OK):
            raise InputError(f"{what} {p}: cannot write to this device or pipe (permission denied)")
        return p
    real = _real(p)
    if real.is_dir():
        raise InputError(f"{what} {p}: is a folder; give a file name inside it")
    if check is not None:
        check(p)
    for src in inputs:
        if src is None:
            continue
        if os.path.exists(src) and os.path.exists(real) and _same(real, src):
            raise InputError(f"{what} {p}: this is also an input of the command ({src}); writing it would "
                             "destroy it: choose another output name")
    folder = real.parent
    if not folder.exists():
        raise InputError(f"{what} {p}: the folder {folder} does not exist; create it first "
                         f"(mkdir -p {folder}) or choose another path")
    if not folder.is_dir():
        raise InputError(f"{what} {p}: {folder} is not a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise InputError(f"{what} {p}: cannot write in the folder {folder} (permission denied); "
                         "choose a folder you may write to")
    if real.exists() and not os.access(real, os.W_OK):
        raise InputError(f"{what} {p}: the existing file is read-only; make it writable or choose another name")
    if len(real.name.encode()) > 240:
        raise InputError(f"{what} {p}: the file name is too long ({len(real.name.encode())} bytes); choose a "
                         "shorter one")
    return p


def check_targets(targets: Iterable, *, inputs: Iterable = ()) -> list[Path]:
    """Validate several targets at once: each as :func:`check_target`, and none given twice.

    ``targets`` holds ``(path, what)`` or ``(path, what, check)`` tuples; ``None`` paths are
    skipped (an output that was not asked for)."""
    inputs = [i for i in inputs if i is not None]
    seen: dict = {}
    out = []
    for t in targets:
        path, what, check = (tuple(t) + (None,))[:3]
        if path is None:
            continue
        p = check_target(path, what=what, inputs=inputs, check=check)
        key = _real(p)
        if key in seen and not _is_special(p):
            raise InputError(f"{what} {p}: the same file is also given to {seen[key]}; give each output its own name")
        seen[key] = what
        out.append(p)
    return out


class _Guarded:
    """A file object whose write errors become InputError (for the caller's ``with`` block)."""

    def __init__(self, fh, shown, what):
        self._fh, self._shown, self._what = fh, shown, what

    def write(self, data):
        try:
            return self._fh.write(data)
        except OSError as exc:
            raise write_error(self._shown, exc, self._what) from exc

    def writelines(self, lines):
        for ln in lines:
            self.write(ln)

    def flush(self):
        try:
            self._fh.flush()
        except OSError as exc:
            raise write_error(self._shown, exc, self._what) from exc

    def __getattr__(self, name):
        return getattr(self._fh, name)


STALE_PART_SECONDS = 300.0  # a temporary file of ours untouched this long was left by a killed process


def sweep_stale(real: Path) -> int:
    """Remove the temporary files of ours for ``real`` (``.NAME.XXXXXXXX.part``) that no process has
    written for :data:`STALE_PART_SECONDS` (left by a process killed with SIGKILL, or a power cut);
    the number removed."""
    stem = real.name[:120]
    pat = re.compile(r"^\." + re.escape(stem) + r"\.[0-9a-f]{8}\.part$")
    n = 0
    try:
        entries = list(os.scandir(real.parent if str(real.parent) else "."))
    except OSError:
        return 0
    now = time.time()
    for e in entries:
        if pat.match(e.name):
            try:
                if now - e.stat(follow_symlinks=False).st_mtime > STALE_PART_SECONDS and e.is_file(follow_symlinks=False):
                    os.unlink(e.path)
                    n += 1
            except OSError:
                pass
    return n


def _temp_beside(real: Path):
    """(fd, path) of a new temporary file beside ``real``, created with the usual permissions (and
    the stale ones of an earlier, killed write swept first)."""
    stem = real.name[:120]
    sweep_stale(real)
    for _ in range(100):
        tmp = real.with_name(f".{stem}.{secrets.token_hex(4)}.part")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
            return fd, tmp
        except FileExistsError:
            continue
    raise FileExistsError(errno.EEXIST, "no free temporary name", str(real))


@contextmanager
def atomic_open(path, mode: str = "w", *, what: str = "-o", overwrite: bool = True, encoding: str = "utf-8"):
    """Open ``path`` for writing through a temporary file renamed over it on success.

    ``mode`` is "w" (text) or "wb". With ``overwrite=False`` an existing target raises
    FileExistsError (nothing written)."""
    if mode not in ("w", "wb"):
        raise ValueError(f"mode: expected 'w' or 'wb', found {mode!r}")
    shown = Path(path)
    real = _real(shown)
    if _is_special(shown):  # a device or a pipe: nothing to replace, write straight through
        try:
            fh = open(shown, mode, **({"encoding": encoding, "newline": ""} if mode == "w" else {}))
        except OSError as exc:
            raise write_error(shown, exc, what) from exc
        try:
            yield _Guarded(fh, shown, what)
            try:
                fh.flush()
            except OSError as exc:
                raise write_error(shown, exc, what) from exc
        finally:
            try:
                fh.close()
            except OSError:
                pass
        return
    if not overwrite and os.path.lexists(real):
        raise FileExistsError(errno.EEXIST, "file exists", str(real))
    try:
        fd, tmp = _temp_beside(real)
    except OSError as exc:
        raise write_error(shown, exc, what) from exc
    ok = False
    try:
        try:
            fh = os.fdopen(fd, mode, **({"encoding": encoding, "newline": ""} if mode == "w" else {}))
        except Exception:
            os.close(fd)
            raise
        with fh:
            yield _Guarded(fh, shown, what)
            try:
                fh.flush()
                os.fsync(fh.fileno())
            except OSError as exc:
                raise write_error(shown, exc, what) from exc
        try:
            if real.exists():  # keep the permissions of the file being replaced
                os.chmod(tmp, stat.S_IMODE(os.stat(real).st_mode))
        except OSError:
            pass
        try:
            if overwrite:
                os.replace(tmp, real)
            else:
                _place_new(tmp, real)
        except FileExistsError:
            raise
        except OSError as exc:
            raise write_error(shown, exc, what) from exc
        ok = True
        _sync_folder(real.parent)
    finally:
        if not ok or os.path.lexists(tmp):
            try:
                os.unlink(tmp)
            except OSError:
                pass


def _place_new(tmp: Path, real: Path) -> None:
    """Rename ``tmp`` to ``real`` unless ``real`` exists (atomically where hard links work)."""
    try:
        os.link(tmp, real)
    except FileExistsError:
        raise
    except OSError as exc:  # no hard links here (FAT, some network file systems)
        if exc.errno not in (errno.EPERM, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EXDEV, errno.EMLINK,
                             getattr(errno, "ENOSYS", -1)):
            raise
        if os.path.lexists(real):
            raise FileExistsError(errno.EEXIST, "file exists", str(real)) from None
        os.replace(tmp, real)
        return
    os.unlink(tmp)


def _sync_folder(folder: Path) -> None:
    """Make the rename durable (best effort; not every platform can open a folder)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write(path, data, *, what: str = "-o", overwrite: bool = True) -> Path:
    """Write ``data`` (str or bytes) to ``path`` atomically (see :func:`atomic_open`)."""
    with atomic_open(path, "wb" if isinstance(data, (bytes, bytearray)) else "w", what=what,
                     overwrite=overwrite) as fh:
        fh.write(data)
    return Path(path)


def jsonable(v, path: str = "", nulls: list | None = None):
    """Plain JSON values: numpy types unwrapped, non-finite numbers as None (their paths noted)."""
    if isinstance(v, Mapping):
        return {str(k): jsonable(x, f"{path}.{k}", nulls) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x, f"{path}[{i}]", nulls) for i, x in enumerate(v)]
    if isinstance(v, np.ndarray):
        return jsonable(v.tolist(), path, nulls)
    if isinstance(v, (np.floating, np.integer, np.bool_)):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        if nulls is not None:
            nulls.append(path)
        return None
    return v


def strict_json(obj, **kw) -> str:
    """JSON text that any parser reads: numbers that are not finite become null (never NaN)."""
    return json.dumps(jsonable(obj), allow_nan=False, **kw)


def unique_stem(folder, stem: str, suffixes: Iterable[str]) -> str:
    """``stem``, or ``stem-2``, ``stem-3``... : the first for which no ``stem + suffix`` exists in
    ``folder`` (so that two saves in one second never share a name)."""
    folder = Path(folder)
    suffixes = list(suffixes)
    k = 1
    while True:
        s = stem if k == 1 else f"{stem}-{k}"
        if not any(os.path.lexists(folder / f"{s}{x}") for x in suffixes):
            return s
        k += 1


def read_small(path, limit: int, what: str, hint: str = "") -> bytes:
    """The bytes of a small file (a calibration, an export), or one InputError line: a folder,
    larger than ``limit`` bytes (``what`` is a few kB; ``hint`` says what the file may be instead),
    or unreadable."""
    p = Path(path)
    try:
        if p.is_dir():
            raise InputError(f"{p}: is a folder; expected {what}")
        size = p.stat().st_size
        if size > limit:
            raise InputError(f"{p}: {size / 1e6:.1f} MB is far too large for {what} (a few kB); is this a recording?"
                             + (f" {hint}" if hint else ""))
        return p.read_bytes()
    except OSError as exc:
        raise InputError(f"{p}: cannot read {what} ({exc.strerror})") from exc

