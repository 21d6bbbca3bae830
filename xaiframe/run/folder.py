"""The run folder: which folders a run may write into, one run at a time, its common ``run.json`` part,
and the errors of writing it."""
from __future__ import annotations

import shutil
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from xaiframe.run.lock import LOCK_NAME, RunLock
from xaiframe.run.records import RUN_FORMAT, RUN_FORMAT_VERSION, load_run_json


class RunStorageError(OSError):
    """Writing to the run folder failed (disk full, file-size limit, folder removed, ...); the run is stopped.

    ``errno`` and ``filename`` are those of the failed write; the message says
    where the run stopped and how many steps were written before.
    """

    def __init__(self, message: str, errno: int | None = None, filename: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.errno = errno
        self.filename = filename

    def __str__(self) -> str:
        return self.message


class RunFolderNotEmptyError(ValueError):
    """``out_dir`` holds files and ``overwrite`` was not given, or it is not a run folder that may be cleared."""


def storage_reason(exc: OSError) -> str:
    return exc.strerror or str(exc) or type(exc).__name__


def storage_error(out: Path, exc: OSError, where: str, steps_done: int | None) -> RunStorageError:
    """The one error a failed write ends a run with; ``steps_done=None`` before the steps began."""
    if steps_done is None:
        kept = ""
    elif steps_done == 0:
        kept = "; no step had been written yet"
    else:
        kept = f"; the {steps_done} step{'s' if steps_done != 1 else ''} written before {'are' if steps_done != 1 else 'is'} kept"
    return RunStorageError(f"cannot write to run folder {out}: {storage_reason(exc)} ({where}){kept}",
                           errno=getattr(exc, "errno", None), filename=getattr(exc, "filename", None))


#: what a run folder may hold; ``overwrite`` removes these and nothing else
RUN_FILES = {"run.json", "summary.json", "trajectory.csv", "report.html", "metrics.csv", "loop.csv"}


RUN_SUBDIRS = {"records": (".csv",), "fitted": (".json", ".npz")}


def is_run_folder(path: Path) -> bool:
    """True when ``path/run.json`` is a real file (not a link) holding a valid xaiframe run description."""
    run_json = path / "run.json"
    if run_json.is_symlink() or not run_json.is_file():
        return False
    try:
        load_run_json(path)
    except (OSError, ValueError):
        return False
    return True


def foreign_entries(path: Path) -> list[str]:
    """Entries of a run folder that xaiframe did not write (a user's notes, a link, another tool's files)."""
    foreign = []
    for p in sorted(path.iterdir()):
        if p.name == LOCK_NAME:
            continue
        if p.is_symlink():
            foreign.append(p.name)
        elif p.is_dir():
            allowed = RUN_SUBDIRS.get(p.name)
            if allowed is None:
                foreign.append(p.name + "/")
                continue
            for q in sorted(p.iterdir()):
                if q.is_symlink() or not q.is_file() or q.suffix not in allowed:
                    foreign.append(f"{p.name}/{q.name}")
        elif not (p.name in RUN_FILES or (p.name.startswith("episode-") and p.suffix == ".gif")):
            foreign.append(p.name)
    return foreign


def open_run_folder(out: Path, overwrite: bool, say) -> RunLock:
    """Create/lock ``out``; refuse a non-empty folder unless ``overwrite`` and it is a run folder (then clear it)."""
    if out.exists() and not out.is_dir():
        raise RunFolderNotEmptyError(f"output folder {out} exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RunStorageError(f"cannot create run folder {out}: {storage_reason(exc)}", errno=exc.errno,
                              filename=exc.filename) from exc
    lock = RunLock(out, warn=say)
    try:
        lock.acquire()
    except OSError as exc:
        raise RunStorageError(f"cannot write to run folder {out}: {storage_reason(exc)} (creating {LOCK_NAME})",
                              errno=exc.errno, filename=exc.filename) from exc
    try:
        entries = sorted(p for p in out.iterdir() if p.name != LOCK_NAME)
        if entries:
            shown = ", ".join(p.name for p in entries[:3]) + (", ..." if len(entries) > 3 else "")
            if not overwrite:
                raise RunFolderNotEmptyError(
                    f"output folder {out} is not empty ({shown}); choose a new folder, or overwrite the run in it "
                    f"(--overwrite; overwrite=True in the library)")
            if not is_run_folder(out):
                raise RunFolderNotEmptyError(
                    f"refusing to overwrite {out}: it is not an xaiframe run folder (no valid run.json of format "
                    f"{RUN_FORMAT!r}) and holds {shown}; nothing was deleted")
            foreign = foreign_entries(out)
            if foreign:
                listed = ", ".join(foreign[:5]) + (", ..." if len(foreign) > 5 else "")
                raise RunFolderNotEmptyError(
                    f"refusing to overwrite {out}: besides the run it holds files xaiframe did not write ({listed}); "
                    f"move them away first; nothing was deleted")
            say(f"overwriting the run in {out}")
            for p in entries:
                try:
                    if p.is_dir() and not p.is_symlink():
                        shutil.rmtree(p)
                    else:
                        p.unlink()
                except OSError as exc:
                    raise RunStorageError(f"cannot clear run folder {out}: {storage_reason(exc)} ({p.name})",
                                          errno=exc.errno, filename=exc.filename) from exc
    except BaseException:
        lock.release()
        raise
    return lock


def close_all(files: Iterable[Any], out: Path, quiet: bool, where: str, steps_done: int) -> None:
    """Close every writer; the first failure raises :class:`RunStorageError` unless ``quiet`` (all are closed)."""
    first: OSError | None = None
    for f in files:
        try:
            f.close()
        except OSError as exc:
            first = first or exc
        except Exception:  # noqa: BLE001 - a secondary error while closing must not hide the first
            pass
    if first is not None and not quiet:
        raise storage_error(out, first, where, steps_done) from first


def default_out_dir(env_name: str) -> Path:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{env_name}-{stamp}"


def base_run_meta(domain: Any, *, env_name: str, agent_name: str, seed: int, control_period_s: float,
                  trust_threshold: float) -> dict[str, Any]:
    """``run.json``'s common part (format, names, units, bounds, timing, trust) for ``domain``; ``methods`` empty.

    The offline runner and a live session (:mod:`xaiframe.live`) both start from it.
    """
    nf, na = len(domain.feature_names), len(domain.action_names)
    return {
        "format": RUN_FORMAT,
        "format_version": RUN_FORMAT_VERSION,
        "env": env_name,
        "agent": agent_name,
        "seed": int(seed),
        "control_period_s": float(control_period_s),
        "feature_names": list(domain.feature_names),
        "feature_units": list(getattr(domain, "feature_units", None) or ("",) * nf),
        "action_names": list(domain.action_names),
        "action_units": list(getattr(domain, "action_units", None) or ("",) * na),
        "state_low": np.asarray(domain.state_low).tolist(),
        "state_high": np.asarray(domain.state_high).tolist(),
        "action_low": np.asarray(domain.action_low).tolist(),
        "action_high": np.asarray(domain.action_high).tolist(),
        "started_at": datetime.now(timezone.utc).isoformat(),
        "finished": False,
        "trust_threshold": float(trust_threshold),
        "methods": {},
    }
