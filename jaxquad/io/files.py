"""Atomic output files: write to a temporary file in the same folder, then rename; sets of them
(`output_set`) that are renamed into place only once every one of them is written; and the
claim of an output folder for one run (`claim_out_dir`: no run replaces another's outputs
unless asked, and no two runs write one folder at once)."""

from __future__ import annotations

import contextlib
import contextvars
import errno as _errno
import io
import json
import math
import os
import tempfile
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator

import numpy as np

from jaxquad.errors import JaxquadError, shown
from jaxquad.io.interrupt import at_interrupt, critical, finished

if TYPE_CHECKING:
    import argparse


class OutputError(OSError):
    """An output set could not be written (a full disk, an I/O error); str() is one line.

    None of the set was put in place and the folder's earlier files are as they were, unless a
    rename failed partway (its message says how many landed).
    """


class _PendingSet:
    """The outputs `output_set` holds back: absolute path -> temporary file beside it."""

    def __init__(self, folder: Path, names: tuple[str, ...]):
        self.folder = Path(os.path.abspath(folder))
        self.names = frozenset(names)
        self.pending: dict[Path, str] = {}

    def holds(self, path: Path) -> bool:
        """Whether `path` is one of the set's files."""
        p = Path(os.path.abspath(path))
        return p.parent == self.folder and p.name in self.names


# The temporaries that open output sets hold back, whichever thread wrote them: an interrupt
# that ends the process removes them (the set will never land).
_HELD: set[str] = set()


# The lock files of the output folders this process holds (`claim_out_dir`).
_LOCKS: set[Path] = set()


def _remove_held() -> None:
    for tmp in list(_HELD):
        _unlink_quietly(tmp)
    for lock in list(_LOCKS):
        _unlink_quietly(lock)


at_interrupt(_remove_held)

# A ContextVar, not a global: a set opened by one thread (or task) leaves another's writes alone.
_ACTIVE_SET: contextvars.ContextVar[_PendingSet | None] = contextvars.ContextVar(
    "jaxquad_output_set", default=None)


def _umask() -> int:
    """The process's umask: read from /proc where there is one, since reading it otherwise
    means setting it (process-wide: another thread could create a file in between)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _unlink_quietly(path: str | os.PathLike) -> None:
    """Remove a temporary file if it is there."""
    try:
        os.unlink(path)
    except OSError:  # already gone, or the disk's error that brought us here
        pass


def atomic_write(path: str | os.PathLike, writer: Callable[[Any], None], mode: str = "wb") -> None:
    """Call writer(file) on a temporary file beside `path`, then rename it over `path`.

    Inside an `output_set` that names `path`, the temporary file is kept and renamed when the
    set closes (with the rest of the set), not now.

    Args:
      path: the file to write.
      writer: called with the open temporary file; writes the content.
      mode: the temporary file's open mode ("wb" or "w").
    """
    path = Path(path)
    with critical():  # an interrupt waits for the file (jaxquad.io.interrupt)
        _atomic_write(path, writer, mode)


def _atomic_write(path: Path, writer: Callable[[Any], None], mode: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as f:
            writer(f)
            f.flush()
            # mkstemp creates the file 0600; give it the mode open() would (0666 less the umask)
            os.fchmod(f.fileno(), 0o666 & ~_umask())
            os.fsync(f.fileno())
        pending = _ACTIVE_SET.get()
        if pending is not None and pending.holds(path):
            key = Path(os.path.abspath(path))
            earlier = pending.pending.pop(key, None)
            if earlier is not None:  # written twice in the set: the last content wins
                _unlink_quietly(earlier)
                _HELD.discard(earlier)
            pending.pending[key] = tmp
            _HELD.add(tmp)
        else:
            os.replace(tmp, path)
    except BaseException as e:
        _unlink_quietly(tmp)
        if isinstance(e, OSError) and e.filename in (None, tmp):
            e.filename = str(path)  # a writer's error names no file; the temporary is no help
        raise


def _fsync_dir(folder: Path) -> None:
    """Make the folder's renames durable (where the platform can open a folder)."""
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


def os_error_line(e: OSError) -> str:
    """One line for an OSError: its message and the file it names.

    (str() of an OSError from the os module shows the errno and quotes the name with repr.)

    Args:
      e: the error.
    """
    if isinstance(e, OutputError) or e.strerror is None:
        return str(e).splitlines()[0] if str(e) else type(e).__name__
    name = e.filename if e.filename is not None else ""
    return f"{e.strerror}: {name}" if name != "" else e.strerror


@contextlib.contextmanager
def output_set(folder: str | os.PathLike, names: tuple[str, ...], *,
               final: bool = False) -> Iterator[None]:
    """Write the files `names` in `folder` as one set: all of them renamed into place, or none.

    Inside the block, `atomic_write` (and every helper here built on it) leaves each of them as
    a temporary file; when the block ends normally they are renamed into place together.  If
    the block raises, the temporaries are removed and the folder keeps its earlier files
    (folders the set created are removed again while empty); an OSError comes out as a
    one-line `OutputError`.

    Renames within one folder cannot fail for lack of space, so a set lands whole or not at all
    except for an I/O error between two renames (no filesystem renames several files at once).

    Args:
      folder: the output folder.
      names: the file names in it that form the set (other files are written at once, e.g. a
        checkpoint that must be on disk when it is written).
      final: the set is the command's results: once it is in place, Ctrl-C no longer ends
        the command (`jaxquad.io.interrupt.finished`), which then exits normally.
    """
    folder = Path(folder)
    created = []  # the folders a write in the set may create, innermost first
    p = Path(os.path.abspath(folder))
    while not os.path.lexists(p) and p.parent != p:
        created.append(p)
        p = p.parent
    pending = _PendingSet(folder, tuple(names))
    token = _ACTIVE_SET.set(pending)
    try:
        yield
    except BaseException as e:
        _ACTIVE_SET.reset(token)
        for tmp in pending.pending.values():
            _unlink_quietly(tmp)
            _HELD.discard(tmp)
        for d in created:  # only while empty: rmdir refuses a folder with anything in it
            try:
                d.rmdir()
            except OSError:
                break
        if isinstance(e, OSError) and not isinstance(e, OutputError):
            raise OutputError(f"cannot write the outputs in {folder}: {os_error_line(e)} "
                              f"(none of them written; earlier ones kept)") from e
        raise
    _ACTIVE_SET.reset(token)
    # the set's own order, so that the last-written file (e.g. the metrics) lands last
    items = list(pending.pending.items())
    with critical():  # all of them: an interrupt waits for the last rename
        for i, (path, tmp) in enumerate(items):
            try:
                os.replace(tmp, path)
                _HELD.discard(tmp)
            except OSError as e:
                for _, rest in items[i:]:
                    _unlink_quietly(rest)
                    _HELD.discard(rest)
                raise OutputError(f"cannot put {path.name} in place in {folder}: "
                                  f"{os_error_line(e)} ({i} of {len(items)} outputs renamed)"
                                  ) from e
        _fsync_dir(pending.folder)
        if final:
            finished()


def to_jsonable(x: Any) -> Any:
    """A value with NumPy / JAX arrays and scalars turned into plain JSON types.

    Args:
      x: dicts, lists, tuples, arrays, NumPy scalars and Python values, nested.

    Returns:
      The same structure of dicts, lists, bools, ints, floats and strings; non-finite floats
      become None (JSON null).
    """
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if hasattr(x, "shape") or isinstance(x, (np.generic,)):
        a = np.asarray(x)
        if a.dtype == bool:
            return a.tolist()
        if np.issubdtype(a.dtype, np.integer):
            return a.tolist()
        return to_jsonable(a.astype(float).tolist()) if a.ndim else to_jsonable(float(a))
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    return x


def write_json(path, obj: Any) -> None:
    """`obj` as strict JSON (indented; non-finite floats as null), written atomically."""
    text = json.dumps(to_jsonable(obj), indent=2, allow_nan=False) + "\n"
    atomic_write(path, lambda f: f.write(text.encode()))


def write_text(path, text: str) -> None:
    """`text` as UTF-8, written atomically."""
    atomic_write(path, lambda f: f.write(text.encode()))


def write_npz(path, **arrays: Any) -> None:
    """Arrays as a compressed .npz (np.load reads it), written atomically, whose bytes depend
    only on the arrays.

    The zip entries get a fixed timestamp: np.savez_compressed stamps the current time, so two
    equal runs would write different bytes.

    Args:
      path: the file to write.
      **arrays: name -> array (no pickled objects).
    """

    def writer(f):
        with zipfile.ZipFile(f, "w", zipfile.ZIP_DEFLATED) as z:
            for k, v in arrays.items():
                buf = io.BytesIO()
                np.lib.format.write_array(buf, np.asanyarray(v), allow_pickle=False)
                info = zipfile.ZipInfo(k + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
                info.compress_type = zipfile.ZIP_DEFLATED
                info.external_attr = 0o644 << 16
                z.writestr(info, buf.getvalue())

    atomic_write(path, writer)


def remove_stale_temporaries(folder: str | os.PathLike) -> list[Path]:
    """Delete the temporary files `atomic_write` leaves behind when a process is killed.

    A process killed (SIGKILL, power loss) between creating and renaming a temporary file
    leaves `.<name>.<random>.tmp` in the folder.

    Args:
      folder: the output folder (nothing happens if it is not a folder).

    Returns:
      The paths of the files found (each removed where it could be).
    """
    folder = Path(folder)
    if not folder.is_dir():
        return []
    stale = [p for p in folder.iterdir()
             if p.is_file() and p.name.startswith(".") and p.name.endswith(".tmp")
             and p.name.count(".") >= 3]
    for p in stale:
        try:
            p.unlink()
        except OSError:
            pass
    return stale


def save_figure(fig, path, **kwargs: Any) -> None:
    """A matplotlib figure in the format its suffix names (png without one), written atomically."""
    fmt = Path(path).suffix.lstrip(".") or "png"
    atomic_write(path, lambda f: fig.savefig(f, format=fmt, **kwargs))


def _no_duplicate_keys(pairs: list[tuple[str, Any]]) -> dict:
    """json's object hook: a key given twice is an error (json.load would keep the last)."""
    out: dict = {}
    for k, v in pairs:
        if k in out:
            raise ValueError(f"duplicate key {k!r}")
        out[k] = v
    return out


def read_json_object(path: str | os.PathLike, what: str = "gains") -> dict:
    """Read a JSON object from a file, with user-facing errors.

    Args:
      path: the file.
      what: what the file holds, for the messages (e.g. "gains").

    Returns:
      The object, as a dict.

    Raises:
      JaxquadError: one line naming `what` and the path, for a missing, unreadable or malformed
        file, a key given twice, or one that holds something other than an object.
    """
    try:
        with open(path) as f:
            data = json.load(f, object_pairs_hook=_no_duplicate_keys)
    except FileNotFoundError:
        raise JaxquadError(f"{what} file not found: {shown(path)}")
    except IsADirectoryError:
        raise JaxquadError(f"{what} path is a folder, not a file: {shown(path)}")
    except (OSError, ValueError) as e:  # ValueError: a NUL in the name, bad UTF-8, bad JSON
        raise JaxquadError(f"cannot read {what} file {shown(path)}: {e}".splitlines()[0])
    if not isinstance(data, dict):
        raise JaxquadError(f"{what} file {shown(path)} must hold a JSON object")
    return data


def _shown(path: Path, most: int = 160) -> str:
    """A path for a one-line message: a name too long for the OS is cut in the middle."""
    text = str(path)
    return text if len(text) <= most else f"{text[:most // 2]}...{text[-most // 2:]}"


def _dangling_link(path: Path) -> str | None:
    """Why the symlink `path` leads nowhere ("a symlink loop", ...); None if it is fine.

    Args:
      path: any path (None comes back for one that is no symlink, or a link that resolves).
    """
    if not path.is_symlink():
        return None
    try:
        os.stat(path)
    except OSError as e:
        return "a symlink loop" if e.errno == _errno.ELOOP else "a symlink to a missing target"
    return None


def check_out_dir(path: str | os.PathLike, flag: str = "--out", files: tuple[str, ...] = (),
                  folders: tuple[str, ...] = ()) -> Path:
    """Refuse an output folder that cannot be written, *before* a long run starts.

    Nothing is created here.  Refused, as a one-line `JaxquadError`: an empty name, an existing
    non-folder, a symlink (the folder or one above it) that leads nowhere, a folder without
    write access, a name the OS refuses (too long, ...), or one where an output file's name
    (`files`) is taken by something that is not a file, or an output subfolder's (`folders`)
    by something that is not a folder.

    Args:
      path: the folder the command will write.
      flag: the option that named it, for the message.
      files: output file names in it.  folders: output subfolder names in it.
    """
    if str(path).strip() == "":
        raise JaxquadError(f"{flag} must name a folder (got an empty string)")
    if "\x00" in str(path):  # os calls refuse it with ValueError, not OSError
        raise JaxquadError(f"{flag} {str(path)!r} contains a NUL character")
    out = Path(path)
    try:
        return _check_out_dir(out, flag, files, folders)
    except OSError as e:  # ENAMETOOLONG, EACCES on a folder above, ...: the user's path
        raise JaxquadError(f"{flag} {_shown(out)} cannot be used: {e.strerror or e}")


def _check_out_dir(out: Path, flag: str, files: tuple[str, ...], folders: tuple[str, ...]
                   ) -> Path:
    """check_out_dir's checks; an OSError from them is the caller's to word."""
    if out.exists() and not out.is_dir():
        raise JaxquadError(f"{flag} {_shown(out)} exists and is not a folder")
    probe = out
    while not probe.exists():  # the nearest existing ancestor must be a writable folder
        # exists() is False for a symlink that leads nowhere: mkdir would fail on it only
        # after the run (FileExistsError), so it is refused here
        why = _dangling_link(probe)
        if why is not None:
            above = "" if probe == out else f": {_shown(probe)}"
            raise JaxquadError(f"{flag} {_shown(out)}{above} is {why}")
        if probe.parent == probe:
            break
        probe = probe.parent
    try:  # os.access says yes to root even on /proc: try a file (removed at once) instead
        fd, tmp = tempfile.mkstemp(prefix=".jaxquad-probe.", dir=probe)
        os.close(fd)
        os.unlink(tmp)
    except OSError as e:
        # the errno is the OS's answer to creating a file in `probe` (procfs says ENOENT):
        # name the folder that refused, and quote the OS
        where = "there" if probe == out else f"in {_shown(probe)}, the nearest existing folder"
        raise JaxquadError(f"{flag} {_shown(out)} cannot be written: no file can be created "
                           f"{where} (the OS says: {e.strerror or e})")
    for name in files:
        if (out / name).exists() and not (out / name).is_file():
            raise JaxquadError(f"{flag} {_shown(out)}: its output {name} exists and is not a file")
    for name in folders:
        if (out / name).exists() and not (out / name).is_dir():
            raise JaxquadError(f"{flag} {_shown(out)}: {name} exists and is not a folder")
        why = _dangling_link(out / name)  # a file's link is replaced by the rename; not a folder's
        if why is not None:
            raise JaxquadError(f"{flag} {_shown(out)}: {name} is {why}")
    return out


def add_out_arguments(s: "argparse.ArgumentParser", required: bool = True,
                      resume: str | None = None) -> None:
    """Add the flags every command that writes a folder takes (see `claim_out_dir`): --out,
    --force, --quiet, and --resume where the command can continue an interrupted run.

    Args:
      s: the subcommand's argparse parser.
      required: whether --out must be given.
      resume: the help text of --resume; None: the command has no --resume.
    """
    s.add_argument("--out", required=required, default=None, help="output folder (refused if "
                   "it holds an earlier run's outputs, unless --force" +
                   (" or --resume" if resume else "") + ")")
    s.add_argument("--force", action="store_true", help="replace the outputs of an earlier run "
                   "in --out")
    if resume:
        s.add_argument("--resume", action="store_true", help=resume)
    s.add_argument("--quiet", action="store_true", help="no progress bar or compile messages")


def resume_hint(command: str, config: str, out: Path) -> str:
    """How to continue an interrupted run, as the interrupt line says it."""
    import shlex

    return (f"resume with: jaxquad {command} {shlex.quote(str(config))} --out "
            f"{shlex.quote(str(out))} --resume")


LOCK_NAME = ".jaxquad.lock"


def _holder(lock_path: Path) -> str:
    """The pid recorded in a lock file, as text for a message ('' if unreadable)."""
    try:
        pid = lock_path.read_text().strip()
    except OSError:
        return ""
    return f" (pid {pid})" if pid.isdigit() else ""


@contextlib.contextmanager
def claim_out_dir(path: str | os.PathLike, *, files: tuple[str, ...] = (),
                  folders: tuple[str, ...] = (), force: bool = False,
                  resumable: tuple[str, ...] = (), resume: bool = False,
                  flag: str = "--out") -> Iterator[Path]:
    """Hold an output folder for one run: refuse another run's results, and other writers.

    Every command that writes a folder goes through here, before its run starts:

    - the checks of `check_out_dir` (a folder that cannot be written is refused at once);
    - a folder that already holds any of the outputs (`files`, `folders`) is refused unless
      `force` (replace them) or, where the command can continue a run, `resume` (the
      message names the flags that apply);
    - an advisory lock (`LOCK_NAME` in the folder, `fcntl.flock`) held until the block ends: a
      second process (or a second claim in this one) on the same folder is refused while the
      first runs.  The lock file is removed when the block ends; the kernel drops the lock of a
      process that dies, so a killed run leaves at most an unlocked file, which the next run
      takes over.

    The folder is created here (the lock lives in it); when the block raises, the folders it
    created are removed again if they are empty.

    Args:
      path: the output folder.
      files: its output file names.  folders: its output subfolder names.
      force: replace earlier outputs.
      resumable: the outputs whose presence means a run can be continued (its checkpoint):
        the refusal then names `--resume` too.
      resume: the command continues the run in the folder; its outputs are expected.
      flag: the option that named the folder, for the messages.

    Yields:
      The folder, as a Path.
    """
    out = check_out_dir(path, flag, files=files, folders=folders)
    if not (force or resume):
        found = [n for n in (*files, *folders) if os.path.lexists(out / n)]
        if found:
            hint = "--force to replace them"
            if any(n in found for n in resumable):
                hint = "--resume to continue that run, or " + hint
            shown = ", ".join(found[:4]) + (", ..." if len(found) > 4 else "")
            raise JaxquadError(f"{flag} {_shown(out)} holds an earlier run's outputs ({shown}); "
                               f"pass {hint}, or choose another folder")
    created = []
    p = Path(os.path.abspath(out))
    while not os.path.lexists(p) and p.parent != p:
        created.append(p)
        p = p.parent
    lock_path = out / LOCK_NAME
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd = _lock(lock_path)
    except OSError as e:
        raise JaxquadError(f"{flag} {_shown(out)} cannot be used: {e.strerror or e}")
    if fd is None:
        raise JaxquadError(f"{flag} {_shown(out)} is in use by another jaxquad run"
                           f"{_holder(lock_path)}; wait for it to end, or choose another "
                           "folder")
    try:
        yield out
    except BaseException:
        _unlock(fd, lock_path)
        for d in created:  # only while empty
            try:
                d.rmdir()
            except OSError:
                break
        raise
    _unlock(fd, lock_path)


def _lock(lock_path: Path) -> int | None:
    """Take the lock file `lock_path` (created if missing): its descriptor, or None while
    another holds it.  Retried when the file was removed or replaced between our open and our
    lock (its holder was releasing it), so that the lock held is the one the name leads to."""
    import fcntl

    while True:
        fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            return None
        try:
            same = os.stat(lock_path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
            _LOCKS.add(lock_path)
            return fd
        os.close(fd)


def _unlock(fd: int, lock_path: Path) -> None:
    """Remove the lock file, then release it (in this order: see `_lock`)."""
    _LOCKS.discard(lock_path)
    _unlink_quietly(lock_path)
    os.close(fd)
