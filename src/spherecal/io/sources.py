"""Input files that cannot be read twice or are not UTF-8, made into plain files once.

The readers open a file more than once (its format is told from its first bytes, its layout
sniffed, then its data read in blocks). A named pipe (a logger writing into a FIFO), a character
device or standard input can be read only once, and reopening a FIFO waits for a writer that has
gone: :func:`readable` reads such an input once, to its end, into a temporary file. Text in UTF-16
or UTF-32 (with its byte-order mark: Excel's "Unicode text") is converted to UTF-8 the same way.
Regular UTF-8 files are returned as they are. The temporary folder is removed when the process
exits (:func:`cleanup`, also called by the command line's signal handlers).
"""

from __future__ import annotations

import atexit
import codecs
import os
import shutil
import stat
import sys
import tempfile
from pathlib import Path

from ..errors import InputError

_BOMS = [(codecs.BOM_UTF32_LE, "utf-32"), (codecs.BOM_UTF32_BE, "utf-32"), (codecs.BOM_UTF16_LE, "utf-16"),
         (codecs.BOM_UTF16_BE, "utf-16")]  # UTF-32 first: its little-endian mark starts like UTF-16's
_made: dict[str, Path] = {}
_notes: dict[str, str] = {}
_folder: list[Path] = []


def _temp_for(name: str) -> Path:
    if not _folder:
        _folder.append(Path(tempfile.mkdtemp(prefix="spherecal-input-")))
        atexit.register(cleanup)
    return _folder[0] / (Path(name).name or "stdin.txt")


def cleanup() -> None:
    """Remove the temporary copies (idempotent)."""
    while _folder:
        shutil.rmtree(_folder.pop(), ignore_errors=True)
    _made.clear()


def note_for(path) -> str | None:
    """What was done to make ``path`` readable (a pipe read once, UTF-16 converted), or None."""
    return _notes.get(str(path))


def readable(path) -> Path:
    """A path the readers can open as often as they need: ``path`` itself for a regular UTF-8 (or
    binary) file; for a pipe, a device or ``-`` (standard input) a temporary copy of everything
    it delivers; for UTF-16/UTF-32 text a temporary UTF-8 copy.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    Path

    Raises
    ------
    InputError
        The input cannot be read, or its UTF-16/32 text is broken.
    """
    key = str(path)
    if key in _made:
        return _made[key]
    if key == "-":
        src = sys.stdin.buffer
        out = _copy(src, key, "standard input")
        return out
    p = Path(path)
    try:
        st = os.stat(p)
    except OSError:
        return p  # missing: the reader says so
    if stat.S_ISFIFO(st.st_mode) or stat.S_ISCHR(st.st_mode) or stat.S_ISSOCK(st.st_mode):
        try:
            with open(p, "rb") as fh:
                return _copy(fh, key, "a pipe" if stat.S_ISFIFO(st.st_mode) else "a device")
        except OSError as exc:
            raise InputError(f"{p}: cannot read it ({exc.strerror})") from None
    if not stat.S_ISREG(st.st_mode):
        return p
    try:
        with open(p, "rb") as fh:
            head = fh.read(4)
    except OSError:
        return p
    enc = next((e for bom, e in _BOMS if head.startswith(bom)), None)
    if enc is None:
        return p
    out = _temp_for(p.name)
    dec = codecs.getincrementaldecoder(enc)(errors="strict")
    try:
        with open(p, "rb") as fh, open(out, "w", encoding="utf-8", newline="") as dst:
            while True:
                chunk = fh.read(1 << 22)
                dst.write(dec.decode(chunk, final=not chunk))
                if not chunk:
                    break
    except UnicodeDecodeError as exc:
        raise InputError(f"{p}: {enc.upper()} text (its byte-order mark says so) that breaks at byte {exc.start}: "
                         "save it again as UTF-8 (\"CSV UTF-8\")") from None
    _made[key] = out
    _notes[str(out)] = f"{p}: {enc.upper()} text, read as UTF-8"
    return out


def _copy(src, key: str, what: str) -> Path:
    out = _temp_for(Path(key).name if key != "-" else "stdin.txt")
    with open(out, "wb") as dst:
        shutil.copyfileobj(src, dst, 1 << 20)
    _made[key] = out
    _notes[str(out)] = f"{key}: {what}, read once to its end"
    return out
