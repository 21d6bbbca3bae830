"""Live mode: explanations beside a running control loop (:class:`LiveSession`), never in its way.

Owns the wall-clock loop (:mod:`.loop`, ``xaiframe live``), the session that
feeds the newest state to one worker process per explainer and collects their
records (:mod:`.session`, its argument checks :mod:`.inputs`, its collector
thread :mod:`.collector`, :mod:`.slot`, :mod:`.worker`), what keeps the
workers in bounds - parent death, hangs, memory (:mod:`.watchdog`) - and what
it hands back (:mod:`.result`), and the sinks it feeds as records arrive (:mod:`.sinks`,
e.g. :class:`xaiframe.export.foxglove.FoxgloveSink`, given by the caller). The run folder, its records and the live run's figures come
from :mod:`xaiframe.run`.

May import: :mod:`xaiframe.run`, :mod:`xaiframe.core` and the plugin host; not
the other modes, not the command line.
"""
from xaiframe.live.result import LiveResult, auto_budget
from xaiframe.live.session import LiveSession

__all__ = ["LiveSession", "LiveResult", "auto_budget"]
