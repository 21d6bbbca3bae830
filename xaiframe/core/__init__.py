"""The framework's core: the protocols and the primitives everything else is built on.

Owns the Explainer, Surrogate and Environment protocols (:mod:`.explainer`,
:mod:`.surrogate`, :mod:`.environment`), the black box (:mod:`.blackbox`), what
an explanation is (:mod:`.explanation`), the checks and bounds every entry point
shares (:mod:`.validation`, :mod:`.names`, :mod:`.limits`, and for text from a
command line :mod:`.argtypes` with its error type :mod:`.errors`), time budgets
(:mod:`.budget`), per-state seeds (:mod:`.seeding`), versioned artifacts
(:mod:`.artifacts`), rollouts (:mod:`.rollout`) and the compute helpers
(:mod:`.jit`, :mod:`.kernels`, :mod:`.threads`).

May import: the standard library and third-party packages only. Nothing of
xaiframe above it (run, agents, modes, cli) and no plugin; the import contracts
in ``pyproject.toml`` check this.
"""
