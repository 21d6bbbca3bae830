"""The operator's live page: any run folder in a browser, replayed or as it is being written.

:func:`serve_run` starts a small local web server on one run folder (an
offline ``compare`` run, finished or interrupted, or a live run still being
written) and returns a handle with the page's ``url`` and ``stop()``. The
server tails the folder's files (:mod:`xaiframe.server.tailer`: new complete
CSV rows every ~25 ms, a partial last row held back until it completes,
indexed in bulk), keeps them as a log of items built from their rows when
asked for (:mod:`xaiframe.server.feed`, :mod:`xaiframe.server.items`) and
streams them to the page over Server-Sent Events (:mod:`xaiframe.server.app`;
a long run's page gets its last steps, asks for blocks of steps and the run
downsampled: neither side holds a day-long run whole). The page
(``static/``: HTML, JS and CSS served from the package, nothing from a CDN)
draws the environment's scene (``EnvSpec.scene`` / ``scene_shapes``, or
state bars for an environment without one), the agent's action and, per
method, the latest explanation with its age, its trust label, attribution
bars in the operator groups or for all features, the counterfactual
sentence and overlay and the LMT's decision path; a timeline of latency or
staleness and trust; play/pause, a step slider, speed, and keys (space,
←/→). ``xaiframe view RUN_DIR`` and ``xaiframe live --serve`` use it
(:mod:`xaiframe.cli.view`).

Why this server library. The page needs a push stream to several clients
at 20 Hz, clean shutdown from a background thread, and a server that is
correct about HTTP framing and slow or vanishing clients without our code
having to be. Starlette + uvicorn give exactly that and little else:
``StreamingResponse`` handles a client that disconnects (its generator is
cancelled, nothing else is touched), uvicorn runs in a thread on a socket we
bind ourselves (so port 0 works and the bound address is known), stops on
``should_exit`` with a graceful-shutdown timeout, and both are small, widely
used and actively maintained (starlette is FastAPI's core). The standard
library's ``http.server`` would mean writing the threading, keep-alive and
streaming edge cases ourselves; aiohttp would do as well but brings its own
larger stack. No template engine, no websockets, no pickle: the page is
static files and JSON.

Security: ``127.0.0.1`` by default (Host header checked against DNS
rebinding); any other address needs a token (random when not given), checked
in constant time on every request and stream; a connection has 10 s to send
its headers and at most 64 are served at once; only the run folder's own files
are read (regular files whose real path is inside it) and only the package's
own assets are served, looked up by exact name.

May import: :mod:`xaiframe.viz` (the sentences and tree paths the page shows),
:mod:`xaiframe.run`, :mod:`xaiframe.core` and the plugin host; not the command
line.
"""
from typing import Any

__all__ = ["serve_run", "ServerHandle", "DEFAULT_HOST"]


def __getattr__(name: str) -> Any:
    """The server itself is imported on first use, so ``xaiframe --help`` (which adds ``view``) stays light."""
    if name in __all__:
        from xaiframe.server import app  # lazy: starlette and uvicorn load only when a page is served

        return getattr(app, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
