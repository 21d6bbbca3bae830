"""Agents from outside: your own gymnasium environment and agent file, loaded without a plugin.

Owns :func:`~xaiframe.agents.own_agent.from_gym` and the ``--gym-id/--agent``
options (:mod:`.own_agent`), any Box-space gymnasium environment as an
:class:`~xaiframe.XaiEnv` (:mod:`.gym_adapter`), and stable-baselines3 zips
loaded without unpickling them (:mod:`.sb3_safe`, :mod:`.sb3_zip`).

May import: :mod:`xaiframe.core` only.
"""
