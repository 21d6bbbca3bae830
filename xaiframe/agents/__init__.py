"""Agents from outside: your own gymnasium environment and agent file, loaded without a plugin.

Owns :func:`~xaiframe.agents.own_agent.from_gym` and the ``--gym-id/--agent``
options (:mod:`.own_agent`, :mod:`.options`), any gymnasium environment with
Box observations and Box or Discrete actions as an :class:`~xaiframe.XaiEnv`
(:mod:`.gym_adapter`; discrete agents' outputs: :mod:`.discrete`),
stable-baselines3 and sb3-contrib zips loaded without unpickling them
(:mod:`.sb3_safe`, :mod:`.sb3_zip`), torch state-dict policies
(:mod:`.torch_policy`), deployed ONNX/TorchScript models with their sidecar
(:mod:`.deployed`), and the ONNX export of a policy (:mod:`.mlp`,
:mod:`.onnx_export`, :mod:`.export_agent`).

May import: :mod:`xaiframe.core`, :mod:`xaiframe.plugins` and
:mod:`xaiframe.hookspecs` (to register an own agent's environment).
"""
