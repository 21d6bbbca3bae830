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
    policy = NumpyPolicy(**kw)
    np.testing.assert_array_equal(policy(X), want)
    # the compiled one-state path rounds the same way: through this layer every row equals torch's bitwise too
    np.testing.assert_array_equal(np.concatenate([policy(X[i:i + 1]) for i in range(100)]), want[:100])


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


def _random_policy(rng, sizes, activation, squash, normalize):
    from xaiframe_envs.numpy_policy import NumpyPolicy

    weights = [(rng.normal(scale=1 / np.sqrt(a), size=(b, a)), rng.normal(scale=0.1, size=b))
               for a, b in zip(sizes[:-1], sizes[1:])]  # torch's (out, in) layout, as the npz files hold it
    kw = dict(obs_mean=rng.normal(size=sizes[0]), obs_var=rng.uniform(0.2, 3.0, size=sizes[0]), clip_obs=2.5) \
        if normalize else {}
    return NumpyPolicy(weights, activation=activation, squash=squash, **kw)


@pytest.mark.parametrize("activation", ["relu", "tanh"])
@pytest.mark.parametrize("squash", [False, True])
@pytest.mark.parametrize("normalize", [False, True])
def test_one_state_kernel_equals_the_numpy_forward(activation, squash, normalize):
    """The compiled one-state path computes the batch path's function: the same normalisation, clip,
    activations, squash and final clip, to float32 rounding (the products' sums are ordered differently)."""
    rng = np.random.default_rng(7)
    policy = _random_policy(rng, [6, 40, 33, 3], activation, squash, normalize)
    X = rng.normal(scale=3.0, size=(300, 6))
    batch = policy._forward(X)  # the NumPy path, whatever the batch size
    one = np.concatenate([policy(X[i:i + 1]) for i in range(len(X))])
    assert one.dtype == np.float64 and one.shape == batch.shape
    np.testing.assert_allclose(one, batch, rtol=0, atol=2e-6)
    assert np.all(np.abs(one) <= 1.0)
    # a wrong activation or a missing squash/clip would be far off, not 1e-6: check the test can tell
    other = _random_policy(np.random.default_rng(7), [6, 40, 33, 3], "tanh" if activation == "relu" else "relu",
                           squash, normalize)
    assert np.abs(np.concatenate([other(X[i:i + 1]) for i in range(50)]) - batch[:50]).max() > 1e-3


@pytest.mark.parametrize("name", ["pendulum", "docking"])
def test_one_state_kernel_on_the_shipped_agents(name):
    policy, _ = load_numpy_policy(AGENT_DIR / f"{name}.npz")
    X = np.random.default_rng(2).normal(scale=3.0, size=(200, policy.n_inputs))
    one = np.concatenate([policy(X[i:i + 1]) for i in range(len(X))])
    np.testing.assert_allclose(one, policy._forward(X), rtol=0, atol=5e-6)


def test_a_nan_state_gives_nan_actions_on_both_paths():
    """Neither path hides a NaN behind a ReLU or a clip (the black box's output check then reports it)."""
    policy = _random_policy(np.random.default_rng(3), [4, 16, 2], "relu", True, True)
    x = np.array([[0.5, np.nan, 0.1, 0.2]])
    assert np.isnan(policy(x)).all()
    assert np.isnan(policy._forward(x)).all()


def test_scaled_policy_is_scale_action_of_the_policy_bitwise():
    """``scaled`` maps the actions to physical units inside the forward pass: bitwise
    ``XaiEnv.scale_action`` of the unscaled actions, for one state (the kernel) and for batches (NumPy)."""
    from xaiframe_envs.docking.env import DockingEnv

    env = DockingEnv()
    policy, _ = load_numpy_policy(AGENT_DIR / "docking.npz")
    scaled = policy.scaled(env.action_low, env.action_high)
    X = env.sample_states(400, np.random.default_rng(4))
    np.testing.assert_array_equal(scaled(X), env.scale_action(policy(X)))
    for i in range(20):
        np.testing.assert_array_equal(scaled(X[i:i + 1]), env.scale_action(policy(X[i:i + 1])))
    assert np.abs(policy(X)).max() <= 1.0 < np.abs(scaled(X)).max()  # the original is left unscaled
    with pytest.raises(ValueError, match="5 entries"):
        policy.scaled(env.action_low[:2], env.action_high[:2])


def test_shipped_black_box_scales_in_the_forward():
    """The shipped docking black box is the policy's forward plus the environment's scaling, bitwise."""
    from xaiframe.plugins import get_environment

    spec = get_environment("docking")
    env, bb = spec.make_env(), spec.load_agent()
    policy, _ = load_numpy_policy(AGENT_DIR / "docking.npz")
    X = env.sample_states(50, np.random.default_rng(5))
    np.testing.assert_array_equal(bb(X), env.scale_action(policy(X)))
    np.testing.assert_array_equal(bb(X[:1]), env.scale_action(policy(X[:1])))
