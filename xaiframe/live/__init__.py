"""Live mode: explanations beside a running control loop (:class:`LiveSession`), never in its way."""
from .session import LiveResult, LiveSession, auto_budget

__all__ = ["LiveSession", "LiveResult", "auto_budget"]
