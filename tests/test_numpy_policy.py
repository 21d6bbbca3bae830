"""The shipped agents' NumPy forward (what their black boxes run) against the torch module it replaces."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from xaiframe_envs.agent import AGENT_DIR, load_numpy_policy, load_policy


@pytest.mark.parametrize("name", ["pendulum", "docking"])
def test_numpy_forward_matches_torch(name):
    net, _ = load_policy(AGENT_DIR / f"{name}.npz")
    policy, _ = load_numpy_policy(AGENT_DIR / f"{name}.npz")
    rng = np.random.default_rng(0)
    X = rng.normal(scale=3.0, size=(2000, policy.n_inputs))  # wide enough to saturate the clip and the squash
    with torch.no_grad():
        want = net(torch.from_numpy(X.astype(np.float32))).double().numpy()
    for n in (1, 5, 2000):  # one state (the control loop), a few, and Kernel SHAP's batches
        got = policy(X[:n])
        assert got.dtype == np.float64 and got.shape == (n, policy.n_outputs)
        # float32 arithmetic, BLAS instead of torch's kernels: equal up to the last bits of a float32
        np.testing.assert_allclose(got, want[:n], rtol=0, atol=1e-5)
    assert np.all(np.abs(policy(X)) <= 1.0)


def test_normalisation_and_clip_are_torchs_exactly():
    """Normalising and clipping round as torch's do: through an exact layer (a power-of-two diagonal, no
    activation: numpy's and torch's tanh differ in the last bit) the outputs are bitwise equal."""
    from xaiframe_envs.numpy_policy import NumpyPolicy
    from xaiframe_envs.torch_policy import PolicyNetwork

    rng = np.random.default_rng(1)
    kw = dict(weights=[(np.eye(4, dtype=np.float32) * 0.25, np.zeros(4, np.float32))], activation="relu",
              squash=False, obs_mean=rng.normal(size=4), obs_var=rng.uniform(0.1, 4.0, size=4), clip_obs=3.0)
    X = rng.normal(scale=10.0, size=(500, 4))
    with torch.no_grad():
        want = PolicyNetwork(**kw)(torch.from_numpy(X.astype(np.float32))).double().numpy()
    np.testing.assert_array_equal(NumpyPolicy(**kw)(X), want)


def test_unknown_activation_is_refused():
    from xaiframe_envs.numpy_policy import NumpyPolicy

    with pytest.raises(ValueError, match="unknown activation 'gelu'"):
        NumpyPolicy([(np.ones((1, 1)), np.zeros(1))], activation="gelu")


def test_shipped_agents_act_without_torch():
    """Explaining a shipped agent needs no torch: building and calling its black box does not import it."""
    code = ("import sys, numpy as np\n"
            "from xaiframe.plugins import get_environment\n"
            "for name in ('pendulum', 'docking'):\n"
            "    spec = get_environment(name)\n"
            "    env, bb = spec.make_env(), spec.load_agent()\n"
            "    bb(np.zeros((3, bb.n_features)))\n"
            "print('torch' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_large_batches_go_through_in_blocks_with_the_same_rows():
    """Past BLOCK_ROWS a batch is evaluated block by block: each block's rows equal a call on that block alone."""
    from xaiframe_envs.numpy_policy import BLOCK_ROWS

    policy, _ = load_numpy_policy(AGENT_DIR / "pendulum.npz")
    X = np.random.default_rng(3).normal(size=(2 * BLOCK_ROWS + 7, policy.n_inputs))
    out = policy(X)
    assert out.shape == (len(X), 1)
    for s in (0, BLOCK_ROWS, 2 * BLOCK_ROWS):
        np.testing.assert_array_equal(out[s:s + BLOCK_ROWS], policy(X[s:s + BLOCK_ROWS]))
