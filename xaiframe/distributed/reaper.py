"""An embedded Ray must not outlive the process that started it: a tag on its processes, a watcher, a sweep.

Ray's driver starts the GCS and the raylet with ``PR_SET_PDEATHSIG``, so they
die with it, but not the raylet's children: after a SIGKILL of an
``explain-dataset --backend ray`` driver, ``ray::DashboardAgent`` and
``ray::RuntimeEnvAgent`` were reparented to init and kept running (they try
to report the raylet's end to the GCS, which is gone, and hang; SIGTERM does
not stop them). Ray's own processes cannot be given a death signal, and they
share the driver's process group and session with whatever else the terminal
runs, so neither identifies them. Instead:

* **A tag.** While ``ray.init`` starts an embedded Ray, the driver's
  environment holds :data:`TAG_VAR` ``= <driver pid>:<its start time>:<nonce>``;
  the GCS, the raylet and everything they start (agents, workers) inherit it,
  and it is removed from the driver's environment again right after, so
  nothing else the driver starts later carries it. ``/proc/<pid>/environ``
  shows it for exactly that cluster's processes (with ``SPT_NOENV=1``, also
  set then, Ray's process titles such as ``ray::IDLE`` are not written over
  the environment, as they otherwise are).
* **A watcher.** Next to the cluster the driver starts this file as a script
  (the standard library only), in its own session so a Ctrl-C or hang-up of the
  driver's terminal does not reach it. It waits on a pipe whose only writer
  is the driver and checks once a second that the driver (its pid with its
  start time) still runs, noting the cluster's processes (those tagged and
  all they started) as it goes. When the pipe closes (the driver shut the
  backend down, or died in any way, SIGKILL included) or the driver is gone, it
  terminates every process with the cluster's tag or noted as one of its
  own, and their children (SIGTERM, SIGKILL after :data:`GRACE_S`), and exits.
* **A sweep at the next start.** Before an embedded Ray starts,
  :func:`reap_stale` kills every process of this user whose tag names a driver
  that no longer runs: a cluster whose watcher was killed as well. A running
  driver's cluster (another command, another user of the machine) is never
  touched: its driver's pid and start time still match.

A process is signalled through a pidfd opened before its start time is
checked again, so a pid reused meanwhile is never signalled. Linux only
(``/proc``); elsewhere these are no-ops. Imports nothing outside the standard
library: it runs as a script.
"""
from __future__ import annotations

import os
import secrets
import select
import signal
import subprocess
import sys
import time
from collections.abc import Callable

__all__ = ["GRACE_S", "TAG_ENVIRONMENT", "TAG_VAR", "driver_running", "new_tag", "reap", "reap_stale", "start_watcher",
           "supported", "tagged"]

#: the environment variable that marks the processes of an embedded Ray started by xaiframe
TAG_VAR = "XAIFRAME_RAY_DRIVER"
#: set with the tag: setproctitle (in Ray's workers and agents) then leaves /proc/<pid>/environ as it is
TAG_ENVIRONMENT = {"SPT_NOENV": "1"}
#: seconds between SIGTERM and SIGKILL
GRACE_S = 2.0
_PROC = "/proc"
_KEY = TAG_VAR.encode() + b"="


def supported() -> bool:
    return sys.platform.startswith("linux") and os.path.isdir(_PROC)


def _stat(pid: int) -> list[str] | None:
    """The fields of ``/proc/<pid>/stat`` after the command name (``[0]`` the state, ``[19]`` the start time)."""
    try:
        with open(f"{_PROC}/{pid}/stat", "rb") as fh:
            return fh.read().rsplit(b")", 1)[1].decode().split()
    except (OSError, IndexError, UnicodeDecodeError):
        return None


def _start_time(pid: int) -> str | None:
    fields = _stat(pid)
    return fields[19] if fields is not None and len(fields) > 19 and fields[0] not in "ZX" else None


def new_tag() -> str:
    """This process's tag: ``<pid>:<start time>:<nonce>``."""
    return f"{os.getpid()}:{_start_time(os.getpid()) or 0}:{secrets.token_hex(4)}"


def driver_running(tag: str) -> bool:
    """Whether the driver a tag names still runs (same pid, same start time; not a zombie)."""
    try:
        pid, start, _ = tag.split(":")
        return _start_time(int(pid)) == start
    except ValueError:
        return False


def _tag_of(pid: int) -> str | None:
    try:
        with open(f"{_PROC}/{pid}/environ", "rb") as fh:
            env = fh.read()
    except OSError:
        return None
    for item in env.split(b"\0"):
        if item.startswith(_KEY):
            return item[len(_KEY):].decode(errors="replace")
    return None


def _scan(tags: dict[tuple[int, str], str | None]) -> dict[int, tuple[int, str, str | None]]:
    """``{pid: (parent pid, start time, tag or None)}`` of this user's running processes (not this one).

    ``tags`` caches each process's tag by ``(pid, start time)``: an environment
    is read once per process, its ``stat`` every scan.
    """
    out: dict[int, tuple[int, str, str | None]] = {}
    if not supported():
        return out
    uid, me = os.getuid(), os.getpid()
    for name in os.listdir(_PROC):
        if not name.isdigit() or int(name) == me:
            continue
        pid = int(name)
        try:
            if os.stat(f"{_PROC}/{name}").st_uid != uid:
                continue
        except OSError:
            continue
        fields = _stat(pid)
        if fields is None or len(fields) <= 19 or fields[0] in "ZX":
            continue
        key = (pid, fields[19])
        if key not in tags:
            tags[key] = _tag_of(pid)
        out[pid] = (int(fields[1]), fields[19], tags[key])
    return out


def tagged() -> dict[int, str]:
    """``{pid: tag}`` of this user's running processes that carry a tag (not this process)."""
    return {pid: tag for pid, (_, _, tag) in _scan({}).items() if tag is not None}


def _members(procs: dict[int, tuple[int, str, str | None]], match: Callable[[str], bool],
             known: dict[int, str]) -> dict[int, str]:
    """``{pid: start time}``: the processes whose tag matches, those of ``known`` still running, all they started.

    ``known`` covers a process whose environment no longer shows the tag (a
    title written over it) and one whose parent, the raylet, is already gone.
    """
    roots = {pid for pid, (_, _, tag) in procs.items() if tag is not None and match(tag)}
    roots |= {pid for pid, start in known.items() if pid in procs and procs[pid][1] == start}
    children: dict[int, list[int]] = {}
    for pid, (ppid, _, _) in procs.items():
        children.setdefault(ppid, []).append(pid)
    out, todo = set(roots), list(roots)
    while todo:
        for child in children.get(todo.pop(), ()):
            if child not in out:
                out.add(child)
                todo.append(child)
    return {pid: procs[pid][1] for pid in out}


def _signal(pid: int, start: str, sig: int) -> bool:
    """Send ``sig`` to ``pid`` if it is still the process that started at ``start`` (through a pidfd if possible)."""
    opener = getattr(os, "pidfd_open", None)
    try:
        fd = opener(pid) if opener is not None else None
    except ProcessLookupError:
        return False
    except OSError:  # a kernel without pidfds (before 5.3)
        fd = None
    try:
        if _start_time(pid) != start:  # gone, or the pid is another process's now
            return False
        if fd is not None and hasattr(signal, "pidfd_send_signal"):
            signal.pidfd_send_signal(fd, sig)
        else:
            os.kill(pid, sig)
        return True
    except OSError:  # gone meanwhile
        return False
    finally:
        if fd is not None:
            os.close(fd)


def reap(match: Callable[[str], bool], known: dict[int, str] | None = None, grace: float = GRACE_S,
         timeout: float = 60.0) -> list[int]:
    """Terminate a cluster: the processes whose tag ``match``es, ``known`` ones (``{pid: start time}``), their children.

    SIGTERM, then SIGKILL after ``grace`` seconds; repeated until none is left
    (a raylet may still start a worker as it goes) or ``timeout`` seconds have
    passed. Returns the pids signalled.
    """
    known = dict(known or {})
    tags: dict[tuple[int, str], str | None] = {}
    signalled: dict[tuple[int, str], float] = {}
    end = time.monotonic() + timeout
    while True:
        members = _members(_scan(tags), match, known)
        known.update(members)
        now = time.monotonic()
        if not members or now > end:
            return sorted({pid for pid, _ in signalled})
        for pid, start in members.items():
            first = signalled.get((pid, start))
            if first is None:
                if _signal(pid, start, signal.SIGTERM):
                    signalled[(pid, start)] = now
            elif now - first >= grace:
                _signal(pid, start, signal.SIGKILL)
        time.sleep(0.05)


def reap_stale() -> list[int]:
    """Kill the processes of embedded Rays whose driver no longer runs (their watcher died too); their pids."""
    running: dict[str, bool] = {}

    def stale(tag: str) -> bool:
        if tag not in running:
            running[tag] = driver_running(tag)
        return not running[tag]

    return reap(stale) if supported() else []


def start_watcher(tag: str) -> subprocess.Popen | None:
    """This file as a script watching the driver for ``tag`` (``None`` where it cannot work).

    The driver keeps the returned process's ``stdin`` open for as long as the
    cluster runs and closes it to let the watcher clean up and exit.
    """
    if not supported():
        return None
    try:
        return subprocess.Popen([sys.executable, "-I", "-S", os.path.abspath(__file__), tag], stdin=subprocess.PIPE,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd="/",
                                start_new_session=True)
    except OSError:
        return None  # the sweep at the next start still cleans up


def _watch(tag: str) -> None:
    """Until the driver closes the pipe on stdin or is gone; then the cluster's processes are reaped.

    Meanwhile, once a second, the cluster's processes are noted (``{pid:
    start time}``), so those are reaped too should their tag have been lost.
    """
    for sig in (signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)

    def mine(t: str) -> bool:
        return t == tag

    tags: dict[tuple[int, str], str | None] = {}
    known: dict[int, str] = {}
    while driver_running(tag):
        procs = _scan(tags)
        known = {pid: start for pid, start in known.items() if pid in procs and procs[pid][1] == start}
        known.update(_members(procs, mine, known))
        try:
            ready, _, _ = select.select([0], [], [], 1.0)
            if ready and not os.read(0, 4096):
                break  # EOF: shut down or died
        except InterruptedError:
            continue
        except OSError:
            break
    reap(mine, known)


if __name__ == "__main__":
    _watch(sys.argv[1])
