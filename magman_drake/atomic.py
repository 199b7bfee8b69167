"""Output files: every file the package writes goes through :func:`atomic_path`, and the CLI
checks every output path with :func:`check_output` before any work starts.

``atomic_path(path)`` yields a temporary name in the target's directory (same suffix, so
``np.savez``, matplotlib and ``wave`` pick the right format and append nothing); when the
block succeeds the file is flushed to disk and renamed over ``path`` (``os.replace``, atomic
on one file system), and on any error, including Ctrl+C or a full disk, the temporary file
is removed: ``path`` then holds its old content, or does not exist.
"""

from magman_drake.errors import MagmanError
import contextlib
import json
import os
import tempfile
from pathlib import Path


class OutputError(MagmanError):
    """An output path that cannot be written; ``str()`` is one line naming the path and option."""


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _umask()


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path next to ``path`` to write to; it replaces ``path`` only on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield tmp
        try:
            mode = os.stat(path).st_mode & 0o777
        except OSError:
            mode = 0o666 & ~_UMASK  # what open() would have given a new file
        os.chmod(tmp, mode)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def write_bytes(path, data: bytes) -> str:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
    return str(path)


def write_text(path, text: str) -> str:
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)
    return str(path)


def write_json(path, obj, **kw) -> str:
    """``obj`` as JSON (serialised before the file is touched)."""
    kw.setdefault("indent", 2)
    return write_text(path, json.dumps(obj, **kw))


def save_npz(path, **arrays) -> str:
    """``np.savez`` to exactly ``path`` (which must end in ``.npz``), atomically."""
    import numpy as np

    with atomic_path(path) as tmp:
        np.savez(tmp, **arrays)
    return str(path)


def save_figure(fig, path, **kw) -> str:
    """``fig.savefig`` atomically (the format from the suffix of ``path``)."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, **kw)
    return str(path)


def check_output(path, option: str, suffixes=None, directory: bool = False):
    """Check an output path before the work that produces it; raise OutputError (one line).

    File outputs (``directory`` false): ``path`` must not be a directory, must end in one of
    ``suffixes`` (if given), and its nearest existing parent must be a writable directory.
    Directory outputs: ``path`` must be a directory or not exist, under a writable directory.
    None passes (the option was not given).
    """
    if path is None:
        return None
    p = Path(path)
    if str(path).strip() == "":
        raise OutputError(f"{option}: empty path")
    if directory:
        if p.exists() and not p.is_dir():
            raise OutputError(f"{path}: {option}: exists and is not a directory (it names a directory of files)")
    else:
        if p.is_dir():
            raise OutputError(f"{path}: {option}: is a directory; give a file name"
                              + (f" ending in {' or '.join(suffixes)}" if suffixes else ""))
        if suffixes and p.suffix.lower() not in suffixes:
            raise OutputError(f"{path}: {option}: must end in {' or '.join(suffixes)}")
    parent = p if directory and p.exists() else p.parent
    while not parent.exists():
        if parent.parent == parent:
            break
        parent = parent.parent
    if parent.exists() and not parent.is_dir():
        raise OutputError(f"{path}: {option}: {parent} is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"{path}: {option}: {parent} is not writable")
    return None
