import numpy as np
import pytest
import torch

from xaiframe import BlackBox, BoxDomain


def test_callable_adapter_shapes_and_counts():
    bb = BlackBox.from_callable(lambda X: X[:, :2] * 2.0, ("a", "b", "c"), ("o1", "o2"))
    out = bb(np.ones((4, 3)))
    assert out.shape == (4, 2) and out.dtype == np.float64
    assert np.allclose(out, 2.0)
    assert bb(np.array([1.0, 2.0, 3.0])).shape == (1, 2)  # single state promoted
    assert bb.n_calls == 2 and bb.n_evaluations == 5


def test_single_output_1d_return_is_promoted():
    bb = BlackBox.from_callable(lambda X: X.sum(axis=1), ("a", "b"), ("s",))
    assert bb(np.array([[1.0, 2.0]])).tolist() == [[3.0]]


@pytest.mark.parametrize("bad,match", [
    (np.ones((2, 4)), r"3 features \(a, b, c\), got width 4"),
    (np.ones((2, 2, 3)), r"shape \(n, 3\)"),
    ("abc", "numeric"),
])
def test_wrong_input_shape_is_named(bad, match):
    bb = BlackBox.from_callable(lambda X: X, ("a", "b", "c"), ("x", "y", "z"))
    with pytest.raises(ValueError, match=match):
        bb(bad)


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_input_names_feature_and_row(value):
    bb = BlackBox.from_callable(lambda X: X, ("a", "b", "c"), ("x", "y", "z"))
    X = np.zeros((5, 3))
    X[3, 1] = value
    with pytest.raises(ValueError, match=r"feature 'b' at row 3"):
        bb(X)


def test_model_returning_wrong_shape_is_caught():
    bb = BlackBox.from_callable(lambda X: np.zeros((len(X), 3)), ("a",), ("o1", "o2"))
    with pytest.raises(ValueError, match=r"returned shape \(2, 3\), expected \(2, 2\)"):
        bb(np.zeros((2, 1)))


def test_duplicate_names_rejected():
    with pytest.raises(ValueError, match="unique"):
        BlackBox.from_callable(lambda X: X, ("a", "a"), ("o",))


def test_torch_adapter_matches_module_and_transform():
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.Tanh(), torch.nn.Linear(8, 2))
    bb = BlackBox.from_torch(net, ("a", "b", "c"), ("o1", "o2"), output_transform=lambda y: 10 * y)
    X = np.random.default_rng(0).normal(size=(6, 3))
    expected = 10 * net(torch.as_tensor(X, dtype=torch.float32)).detach().double().numpy()
    assert np.allclose(bb(X), expected, atol=1e-6)


def test_sb3_adapter_is_deterministic_clipped_and_scaled():
    import gymnasium as gym
    from stable_baselines3 import PPO

    env = gym.make("Pendulum-v1")
    model = PPO("MlpPolicy", env, seed=0, n_steps=64, device="cpu")
    bb = BlackBox.from_sb3(model, ("x", "y", "w"), ("torque",), scale=lambda a: a * 10)
    X = np.random.default_rng(1).uniform(-1, 1, size=(32, 3))
    a1, a2 = bb(X), bb(X)
    assert np.array_equal(a1, a2)  # deterministic policy action
    assert np.all(np.abs(a1) <= 20.0 + 1e-9)  # clipped to [-2, 2] before scaling
    raw, _ = model.predict(X.astype(np.float32), deterministic=True)
    assert np.allclose(a1, np.clip(raw, -2, 2) * 10, atol=1e-5)


def test_box_domain_validates_and_samples_inside():
    d = BoxDomain(("a", "b"), ("o",), [0, -1], [1, 1], [-2], [2])
    X = d.sample_states(1000, np.random.default_rng(0))
    assert X.shape == (1000, 2) and np.all(X >= [0, -1]) and np.all(X <= [1, 1])
    with pytest.raises(ValueError, match="lower bound"):
        BoxDomain(("a",), ("o",), [1], [0], [0], [1])


@pytest.mark.parametrize("bad,match", [
    (np.array([[1.0 + 2.0j, 0.0]]), "complex"),
    ([[1j, 0.0]], "complex"),
    (np.array([["1.0", "2.0"]]), "numeric"),
    (np.array([[None, 1.0]], dtype=object), "non-finite"),  # None becomes NaN, caught as such
    (np.array([["2020-01-01", "2020-01-02"]], dtype="datetime64[D]"), "numeric"),
    ([[1.0, 2.0], [3.0]], "numeric"),
])
def test_complex_and_non_numeric_input_rejected(bad, match):
    seen = []
    bb = BlackBox.from_callable(lambda X: seen.append(X) or X[:, :1], ("a", "b"), ("o",))
    with pytest.raises(ValueError, match=match):
        bb(bad)
    assert not seen  # the model never saw it


def test_numeric_object_and_int_input_accepted():
    bb = BlackBox.from_callable(lambda X: X[:, :1], ("a", "b"), ("o",))
    assert bb(np.array([[1, 2]], dtype=object)).tolist() == [[1.0]]
    assert bb(np.array([[3, 4]], dtype=np.int32)).tolist() == [[3.0]]


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_output_names_black_box_output_and_row(value):
    def fn(X):
        out = np.zeros((len(X), 2))
        out[2, 1] = value
        return out

    bb = BlackBox.from_callable(fn, ("a",), ("o1", "o2"), name="agent_x")
    with pytest.raises(ValueError, match=r"agent_x returned a non-finite value .* output 'o2' at row 2"):
        bb(np.zeros((4, 1)))
    assert bb.n_calls == 0


def test_complex_output_rejected():
    bb = BlackBox.from_callable(lambda X: X[:, :1] * 1j, ("a",), ("o",), name="cplx")
    with pytest.raises(ValueError, match="cplx output must be real"):
        bb(np.ones((1, 1)))


def test_huge_finite_states_pass_but_nan_output_is_caught():
    bb = BlackBox.from_callable(lambda X: X[:, :1] - X[:, 1:], ("a", "b"), ("o",))
    assert bb(np.array([[1e308, 1e308]])).tolist() == [[0.0]]  # the input sum overflows; still finite
    def overflowing(X):
        with np.errstate(over="ignore", invalid="ignore"):
            return (X[:, :1] + X[:, 1:]) - (X[:, :1] + X[:, 1:])

    bad = BlackBox.from_callable(overflowing, ("a", "b"), ("o",))
    with pytest.raises(ValueError, match="non-finite value"):
        bad(np.array([[1e308, 1e308]]))  # inf - inf = nan
