import re

import numpy as np
import pytest
import torch

from sparc.data import TrajectoryDataset, collect, residuals
from sparc.errors import ShapeError
from sparc.mlp import TrainConfig, train_mlp
from sparc.models.scenarios import CrosswalkScenario


@pytest.fixture(scope="module")
def trained():
    scenario = CrosswalkScenario()
    data = collect(scenario, 300, seed=0)
    parts = data.split({"train": 200, "cal": 100}, seed=1)
    x, y = parts["train"].windows(3)
    model, result = train_mlp(x.reshape(-1, 3, x.shape[-1]), y.reshape(-1, 1, 2), TrainConfig(epochs=4))
    return scenario, parts, model, result


def test_training_learns_the_coupled_mean(trained):
    scenario, parts, model, result = trained
    assert result.train_loss[-1] < result.train_loss[0]
    res = residuals(model, parts["cal"])
    # the residual is the pedestrian's noise, whose std is sigma: the MLP has learnt phi
    np.testing.assert_allclose(res.std(axis=(0, 1, 2)), scenario.pedestrian.sigma, rtol=0.05)


def test_folded_inference_equals_the_trained_network(trained):
    _, parts, model, _ = trained
    x, _ = parts["cal"].windows(3)
    flat = x.reshape(-1, 3, x.shape[-1])[:500]
    with torch.no_grad():
        raw = model.network(torch.as_tensor((flat.reshape(500, -1) - model.input_mean) / model.input_std,
                                            dtype=torch.float32)).numpy()
    expected = raw * model.target_std + model.target_mean
    np.testing.assert_allclose(model.predict(flat).reshape(500, -1), expected, rtol=1e-4, atol=1e-4)


def test_predict_checks_shape(trained):
    model = trained[2]
    with pytest.raises(ShapeError, match=re.escape("windows must have shape (batch, 3, 6); got (4, 5, 6)")):
        model.predict(np.zeros((4, 5, 6), np.float32))


def test_dataset_split_is_by_trajectory_and_roundtrips(trained, tmp_path):
    scenario, parts, _, _ = trained
    a, b = parts["train"], parts["cal"]
    starts_a = {tuple(r) for r in a.trajectories.agent_position[:, 0, 0]}
    starts_b = {tuple(r) for r in b.trajectories.agent_position[:, 0, 0]}
    assert not starts_a & starts_b and len(a) == 200 and len(b) == 100
    b.save(tmp_path / "cal.npz")
    again = TrajectoryDataset.load(tmp_path / "cal.npz")
    np.testing.assert_array_equal(again.trajectories.agent_position, b.trajectories.agent_position)
    assert again.scenario == b.scenario
    message = "split sizes {'x': 400} need 400 trajectories; the dataset has 100"
    with pytest.raises(ValueError, match=re.escape(message)):
        b.split({"x": 400})


def test_training_input_errors():
    with pytest.raises(ValueError, match="inputs must hold at least one training sample; got 0"):
        train_mlp(np.zeros((0, 2, 6)), np.zeros((0, 1, 2)))
    with pytest.raises(ValueError, match="inputs must be finite; got 1 NaN"):
        x = np.zeros((4, 2, 6))
        x[0, 0, 0] = np.nan
        train_mlp(x, np.zeros((4, 1, 2)))
    with pytest.raises(ValueError, match="TrainConfig.epochs must be an integer >= 1; got 0"):
        TrainConfig(epochs=0)
    with pytest.raises(ValueError, match="seed must be an integer >= 0; got -1"):
        train_mlp(np.zeros((4, 2, 6)), np.zeros((4, 1, 2)), seed=-1)


def test_the_trainer_takes_its_seed_as_an_argument():
    """The recipe holds no seed; the same seed gives the same weights, another seed others."""
    rng = np.random.default_rng(1)
    x, y = rng.normal(size=(200, 2, 6)), rng.normal(size=(200, 1, 2))
    config = TrainConfig(epochs=1, batch_size=64)
    a, b, c = (train_mlp(x, y, config, seed=s)[0].network.state_dict() for s in (3, 3, 4))
    assert all(torch.equal(a[k], b[k]) for k in a) and not all(torch.equal(a[k], c[k]) for k in a)


def test_training_tensors_are_standardised_block_by_block_with_the_same_bits():
    """``_scaled`` avoids float64 temporaries of the whole array; the float32 values are those of
    the one-shot expression, overflow to inf included."""
    from sparc.mlp import _scaled

    rng = np.random.default_rng(3)
    a = rng.normal(size=(1000, 7)) * rng.choice([1e-30, 1.0, 1e30, 3e38], size=(1000, 7))
    a[500, 2] = np.inf  # outside the rows the scaling comes from
    mean, std = a[:100].mean(axis=0), np.abs(a[:100]).std(axis=0) + 1.0
    with np.errstate(invalid="ignore", over="ignore"):
        expected = torch.as_tensor((a - mean) / std, dtype=torch.float32).numpy()
        got = _scaled(a, mean, std, rows=64)
    assert got.dtype == torch.float32
    np.testing.assert_array_equal(got.numpy(), expected)


def test_compiled_joint_state_and_push_are_numpys():
    """joint_state against np.concatenate (batch and trajectory axes, float32 and float64) and
    HistoryBuffer.push against the numpy shift, value for value; wrong shapes are refused."""
    from sparc.prediction import HistoryBuffer, joint_state

    rng = np.random.default_rng(12)
    for lead, dtype in (((300,), float), ((7, 40), float), ((50,), np.float32)):
        p, v, y = (rng.normal(size=lead + shape).astype(dtype) for shape in ((2,), (2,), (3, 2)))
        got = joint_state(p, v, y)
        want = np.concatenate([p, v, y.reshape(lead + (6,))], axis=-1)
        assert got.dtype == want.dtype
        np.testing.assert_array_equal(got, want)
    buffer, window = HistoryBuffer(4), None
    for _ in range(6):
        z = rng.normal(size=(300, 10)) * 1e3
        got = buffer.push(z).copy()
        window = np.repeat(z.astype(np.float32)[:, None], 4, axis=1) if window is None else np.concatenate(
            [window[:, 1:], z.astype(np.float32)[:, None]], axis=1)
        np.testing.assert_array_equal(got, window)
    with pytest.raises(ShapeError, match=r"z must be \(batch, F\) = \(300, 10\) as the first push; got \(300, 9\)"):
        buffer.push(z[:, :9])
    message = r"y \(\.\.\., N, 2\) with the same leading axes; got \(5, 2\), \(5, 2\) and \(4, 1, 2\)"
    with pytest.raises(ShapeError, match=message):
        joint_state(np.zeros((5, 2)), np.zeros((5, 2)), np.zeros((4, 1, 2)))


@pytest.mark.parametrize("history, horizon", [(1, 1), (3, 1), (5, 15)])
def test_compiled_horizon_windows_are_the_numpy_formulas(trained, history, horizon):
    """TrajectoryDataset.horizon_windows (one compiled pass) against its numpy formulas: the float32
    windows of history_windows and the targets (Y_{t+j} - Y_t) / (j dt), value for value."""
    from sparc.prediction import history_windows

    part = trained[1]["cal"]
    windows, targets = part.horizon_windows(history, horizon)
    starts, y, j = part.steps - horizon + 1, part.trajectories.agent_position, np.arange(1, horizon + 1)
    want_targets = np.stack([y[:, k:k + starts] for k in j], axis=3)
    want_targets -= y[:, :starts, :, None, :]
    want_targets /= j[:, None] * part.dt
    want_windows = history_windows(part.trajectories.joint_states()[:, :-1], history)[:, :starts].astype(np.float32)
    assert windows.dtype == np.float32 and windows.shape == want_windows.shape
    np.testing.assert_array_equal(windows, want_windows)
    np.testing.assert_array_equal(targets.view(np.uint64), want_targets.view(np.uint64))


def _autograd_training(x, y, config, xv, yv, seed):
    """``train_mlp``'s recipe as a plain autograd loop: ``loss.backward()`` then Adam, per mini-batch."""
    from sparc.mlp import _MLP, _scaled, _standardise

    x, t = x.reshape(len(x), -1), y.reshape(len(y), -1)
    (x_mean, x_std), (t_mean, t_std) = _standardise(x), _standardise(t)
    xt, tt = _scaled(x, x_mean, x_std), _scaled(t, t_mean, t_std)
    xv, tv = _scaled(xv.reshape(len(xv), -1), x_mean, x_std), _scaled(yv.reshape(len(yv), -1), t_mean, t_std)
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        net = _MLP(x.shape[1], config.hidden, t.shape[1]).train()
    generator = torch.Generator().manual_seed(seed)
    optim = torch.optim.Adam(net.parameters(), lr=config.lr)
    sched = torch.optim.lr_scheduler.StepLR(optim, step_size=config.lr_step_epochs, gamma=config.lr_gamma)
    train_curve, val_curve = [], []
    for _ in range(config.epochs):
        order = torch.randperm(len(x), generator=generator)
        xs, ts = xt[order], tt[order]
        total = 0.0
        for i in range(0, len(x), config.batch_size):
            optim.zero_grad(set_to_none=True)
            loss = torch.nn.functional.mse_loss(net(xs[i:i + config.batch_size]), ts[i:i + config.batch_size])
            loss.backward()
            optim.step()
            total += loss.item() * len(xs[i:i + config.batch_size])
        sched.step()
        train_curve.append(total / len(x))
        with torch.no_grad():
            val_curve.append(float(torch.nn.functional.mse_loss(net(xv), tv)))
    return net.state_dict(), train_curve, val_curve


@pytest.mark.parametrize("samples, history, features, agents, hidden, batch, threads", [
    (1000, 5, 4, 1, (64, 64), 384, 1),  # the paper's network; partial last batch of 232
    (1000, 5, 4, 1, (64, 64), 384, 2),
    (600, 5, 22, 135, (64, 64), 256, 2),  # the authors' benchmark: 9 pedestrians x 15 steps, 110 -> 270
    (300, 3, 6, 2, (17,), 64, 1),
    (300, 3, 6, 2, (24, 9, 33), 1000, 2),  # one batch, smaller than batch_size
])
def test_training_reproduces_autograd_bit_for_bit(samples, history, features, agents, hidden, batch, threads):
    """The hand-written backward pass gives the weights and losses of ``loss.backward()``, to the bit."""
    rng = np.random.default_rng(samples + agents)
    x = rng.normal(size=(samples, history, features)) * rng.uniform(0.1, 3.0, size=features)
    y = rng.normal(size=(samples, agents, 2)) + x[:, -1:, :1]
    xv, yv = rng.normal(size=(100, history, features)), rng.normal(size=(100, agents, 2))
    config = TrainConfig(epochs=3, batch_size=batch, hidden=hidden, lr=3e-3, lr_step_epochs=2)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        model, result = train_mlp(x, y, config, seed=samples, val_inputs=xv, val_targets=yv)
        weights, train_curve, val_curve = _autograd_training(x, y, config, xv, yv, seed=samples)
    finally:
        torch.set_num_threads(before)
    got = model.network.state_dict()
    assert got.keys() == weights.keys()
    assert all(torch.equal(got[k], weights[k]) for k in weights)
    assert result.train_loss == train_curve
    assert result.val_loss == val_curve
