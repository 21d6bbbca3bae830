"""Where independent tasks run: in this process (``local``) or on a Ray cluster (``ray``).

Commands that fan out embarrassingly parallel work (``explain-dataset``'s
shards, ``compare``'s seeds, ``build-tree``'s trees) hand it to a backend::

    with open_backend("ray", workers=2) as backend:
        ref = backend.share(fitted_explainer)          # shipped once
        for out in backend.run(explain_chunk, chunks, shared=ref, retries=1):
            ...  # TaskOutcome(index, value, error, worker, attempts), in finishing order

The ``local`` backend (the default) runs tasks one after another in this
process, so nothing changes for a user on one machine and Ray is not needed.
The ``ray`` backend needs the optional extra (``pip install 'xaiframe[ray]'``);
without ``address`` it starts an embedded Ray on this machine bound to
127.0.0.1 only and shuts it down afterwards, with ``address`` it joins an
existing cluster (``ray start --head`` ...) and leaves it running. An
embedded Ray does not outlive its driver, SIGKILL included: its processes
are tagged, a watcher reaps them when the driver is gone, and the next start
reaps a stale one (:mod:`.reaper`, Linux).

Trust boundary: Ray moves tasks, the shared object and results between the
processes and machines of the cluster with pickle, so a cluster must only
span machines and users the user trusts (anyone who can reach the cluster's
ports can run code on it). Nothing xaiframe stores on disk is pickled: the
commands write JSON, CSV and parquet only.

Owns the Ray backend and ``open_backend`` with its command-line options; the
backend interface itself (:class:`Backend`, :class:`TaskOutcome`,
:class:`LocalBackend`) is :mod:`xaiframe.run.tasks`, so the run library fans
out without importing Ray. May import: :mod:`xaiframe.run` and
:mod:`xaiframe.core`; not the other modes, not the command line.
"""
from __future__ import annotations

from xaiframe.distributed.backend import BACKENDS, add_backend_options, open_backend
from xaiframe.run.tasks import Backend, LocalBackend, TaskOutcome

__all__ = ["BACKENDS", "Backend", "LocalBackend", "TaskOutcome", "add_backend_options", "open_backend"]
