"""Atomic output files: write to a temporary file in the same folder, then rename."""

from __future__ import annotations

import io
import json
import math
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .errors import JaxquadError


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


def atomic_write(path: str | os.PathLike, writer: Callable[[Any], None], mode: str = "wb") -> None:
    """Call writer(file) on a temporary file beside `path`, then rename it over `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as f:
            writer(f)
            f.flush()
            # mkstemp creates the file 0600; give it the mode open() would (0666 less the umask)
            os.fchmod(f.fileno(), 0o666 & ~_umask())
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def to_jsonable(x: Any) -> Any:
    """NumPy / JAX values to plain JSON types (non-finite floats become null)."""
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
    text = json.dumps(to_jsonable(obj), indent=2, allow_nan=False) + "\n"
    atomic_write(path, lambda f: f.write(text.encode()))


def write_text(path, text: str) -> None:
    atomic_write(path, lambda f: f.write(text.encode()))


def write_npz(path, **arrays: Any) -> None:
    """A compressed .npz (np.load reads it) whose bytes depend only on the arrays: the zip
    entries get a fixed timestamp (np.savez_compressed stamps the current time, so two equal
    runs wrote different bytes)."""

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
    """Delete the temporary files `atomic_write` leaves behind when a process is killed (SIGKILL,
    power loss) between creating and renaming them: `.<name>.<random>.tmp`.  Returns them."""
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
    """Read a JSON object from `path`; a missing, unreadable or malformed file, or one that holds
    something other than an object, is a one-line `JaxquadError` naming `what` and the path."""
    try:
        with open(path) as f:
            data = json.load(f, object_pairs_hook=_no_duplicate_keys)
    except FileNotFoundError:
        raise JaxquadError(f"{what} file not found: {path}")
    except IsADirectoryError:
        raise JaxquadError(f"{what} path is a folder, not a file: {path}")
    except (OSError, ValueError) as e:  # ValueError: a NUL in the name, bad UTF-8, bad JSON
        raise JaxquadError(f"cannot read {what} file {path}: {e}".splitlines()[0])
    if not isinstance(data, dict):
        raise JaxquadError(f"{what} file {path} must hold a JSON object")
    return data


def check_out_dir(path: str | os.PathLike, flag: str = "--out", files: tuple[str, ...] = (),
                  folders: tuple[str, ...] = ()) -> Path:
    """Refuse an output folder that cannot be written *before* a long run starts (nothing is
    created here): an existing non-folder, an empty name, a folder without write access, or
    one where an output file's name (`files`) is taken by something that is not a file, or an
    output subfolder's (`folders`) by something that is not a folder."""
    if str(path).strip() == "":
        raise JaxquadError(f"{flag} must name a folder (got an empty string)")
    if "\x00" in str(path):  # os calls refuse it with ValueError, not OSError
        raise JaxquadError(f"{flag} {str(path)!r} contains a NUL character")
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise JaxquadError(f"{flag} {out} exists and is not a folder")
    probe = out
    while not probe.exists():  # the nearest existing ancestor must be a writable folder
        if probe.parent == probe:
            break
        probe = probe.parent
    try:  # os.access says yes to root even on /proc: try a file (removed at once) instead
        fd, tmp = tempfile.mkstemp(prefix=".jaxquad-probe.", dir=probe)
        os.close(fd)
        os.unlink(tmp)
    except OSError as e:
        raise JaxquadError(f"{flag} {out} cannot be written ({probe}: {e.strerror or e})")
    for name in files:
        if (out / name).exists() and not (out / name).is_file():
            raise JaxquadError(f"{flag} {out}: its output {name} exists and is not a file")
    for name in folders:
        if (out / name).exists() and not (out / name).is_dir():
            raise JaxquadError(f"{flag} {out}: {name} exists and is not a folder")
    return out
