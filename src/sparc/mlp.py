"""The paper's multilayer perceptron predictor and its training (PyTorch is imported here; :mod:`sparc.pipeline`
saves it)."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

from sparc._validation import as_array, check_positive_int
from sparc.errors import ConfigError, ShapeError

__all__ = ["MLPPredictor", "TrainConfig", "TrainResult", "train_mlp"]


class _MLP(nn.Sequential):
    def __init__(self, inputs: int, hidden: tuple[int, ...], outputs: int):
        layers, width = [], inputs
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ReLU(inplace=True)]  # in place: the same numbers, one tensor fewer
            width = h
        super().__init__(*layers, nn.Linear(width, outputs))


class MLPPredictor:
    """The paper's predictor: ``Z window -> Linear(64) -> ReLU -> Linear(64) -> ReLU -> Linear(2N)``.

    Inputs and targets are standardised with mean and std fitted on the training split; the
    scaling is folded into the first and last layers for inference, so ``predict`` is three
    matrix products.
    """

    def __init__(self, *, history: int, features: int, agents: int, hidden=(64, 64),
                 input_mean=None, input_std=None, target_mean=None, target_std=None):
        self.history = check_positive_int(history, "history")
        self.features = check_positive_int(features, "features")
        self.agents = check_positive_int(agents, "agents")
        self.hidden = tuple(int(h) for h in hidden)
        d_in, d_out = self.history * self.features, 2 * self.agents
        self.input_mean = np.zeros(d_in) if input_mean is None else as_array(input_mean, "input_mean", shape=(d_in,))
        self.input_std = np.ones(d_in) if input_std is None else as_array(input_std, "input_std", shape=(d_in,))
        self.target_mean = (np.zeros(d_out) if target_mean is None
                            else as_array(target_mean, "target_mean", shape=(d_out,)))
        self.target_std = np.ones(d_out) if target_std is None else as_array(target_std, "target_std", shape=(d_out,))
        self.network = _MLP(d_in, self.hidden, d_out)
        self._inference: nn.Sequential | None = None

    def _folded(self) -> nn.Sequential:
        """Copy of the network with the standardisation folded into the outer layers."""
        if self._inference is None:
            net = _MLP(self.history * self.features, self.hidden, 2 * self.agents)
            net.load_state_dict(self.network.state_dict())
            first, last = net[0], net[-1]
            with torch.no_grad():
                scale = torch.as_tensor(1.0 / self.input_std, dtype=torch.float32)
                shift = torch.as_tensor(self.input_mean, dtype=torch.float32)
                first.weight.mul_(scale)
                first.bias.sub_(first.weight @ shift)
                out_std = torch.as_tensor(self.target_std, dtype=torch.float32)
                last.weight.mul_(out_std[:, None])
                last.bias.mul_(out_std).add_(torch.as_tensor(self.target_mean, dtype=torch.float32))
            self._inference = net.eval().requires_grad_(False)
        return self._inference

    def predict(self, windows: np.ndarray) -> np.ndarray:
        """``(batch, H, F) -> (batch, N, 2)`` predicted velocities (m/s)."""
        if windows.ndim != 3 or windows.shape[1:] != (self.history, self.features):
            raise ShapeError(f"windows must have shape (batch, {self.history}, {self.features}); got {windows.shape}")
        flat = torch.from_numpy(np.ascontiguousarray(windows, dtype=np.float32).reshape(len(windows), -1))
        with torch.inference_mode():
            out = self._folded()(flat).numpy()
        return out.reshape(len(windows), self.agents, 2).astype(np.float64)

    def invalidate(self) -> None:
        """Forget the folded copy after the weights changed."""
        self._inference = None

    def __getstate__(self) -> dict:
        """Pickle without the folded inference copy (rebuilt on first use)."""
        return {**self.__dict__, "_inference": None}

    def state(self) -> dict:
        """Architecture and standardisation (the weights are ``network.state_dict()``), for saved fits."""
        return {"history": self.history, "features": self.features, "agents": self.agents,
                "hidden": list(self.hidden), "input_mean": self.input_mean.tolist(),
                "input_std": self.input_std.tolist(), "target_mean": self.target_mean.tolist(),
                "target_std": self.target_std.tolist()}


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """The paper's training recipe: Adam(lr), MSE, StepLR halving every ``lr_step_epochs``.

    No seed: :func:`train_mlp` takes it (:func:`sparc.pipeline.fit` gives its ``"train"`` stage seed)."""

    epochs: int = 50
    lr: float = 1e-3
    lr_step_epochs: int = 10
    lr_gamma: float = 0.5
    batch_size: int = 4096
    hidden: tuple[int, ...] = (64, 64)

    def __post_init__(self):
        check_positive_int(self.epochs, "TrainConfig.epochs")
        check_positive_int(self.batch_size, "TrainConfig.batch_size")
        check_positive_int(self.lr_step_epochs, "TrainConfig.lr_step_epochs")
        if not self.lr > 0:
            raise ConfigError(f"TrainConfig.lr must be > 0; got {self.lr!r}")


@dataclass(frozen=True)
class TrainResult:
    """Per-epoch mean training loss and validation loss (MSE of standardised targets), wall time."""

    train_loss: list
    val_loss: list
    seconds: float
    samples: int

    def to_dict(self) -> dict:
        return asdict(self)


def _standardise(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mean, std = a.mean(axis=0), a.std(axis=0)
    return mean, np.where(std > 1e-8 * np.maximum(1.0, np.abs(mean)), std, 1.0)


def _scaled(a: np.ndarray, mean: np.ndarray, std: np.ndarray, rows: int = 1 << 16) -> torch.Tensor:
    """``float32((a - mean) / std)`` for ``a: (S, D)``, a block of ``rows`` at a time: no float64
    temporaries of the whole array (each a few GB for the authors' nine pedestrians)."""
    out = np.empty(a.shape, np.float32)
    for i in range(0, len(a), rows):
        out[i:i + rows] = (a[i:i + rows] - mean) / std
    return torch.from_numpy(out)


class _Backprop:
    """Forward pass, loss and parameter gradients of an ``_MLP`` by hand, into buffers that every
    step (and every validation pass) reuses: autograd and ``net(x)`` allocate each intermediate afresh.

    Layers ``h_k = relu(h_{k-1} W_k^T + b_k)`` for ``k = 1..K`` (no ReLU on ``h_K``), ``h_0 = x: (n, D)``,
    ``W_k: (O_k, O_{k-1})``; loss ``L = mean((h_K - t)^2)`` over the ``n O_K`` entries. Backward:
    ``g_K = 2 (h_K - t) / (n O_K)``, ``dL/dW_k = g_k^T h_{k-1}``, ``dL/db_k = sum_rows g_k``,
    ``g_{k-1} = (g_k W_k) [h_{k-1} > 0]``. These are the kernels ``loss.backward()`` runs, with
    the same operand layouts, so the gradients (and hence the trained weights) are bit-identical.
    """

    def __init__(self, net: _MLP, batch: int):
        self.layers = [m for m in net if isinstance(m, nn.Linear)]
        self.h, self.g = self.buffers(batch), self.buffers(batch)  # h_1..h_K, g_1..g_K
        for m in self.layers:
            m.weight.grad, m.bias.grad = torch.empty_like(m.weight), torch.empty_like(m.bias)

    def buffers(self, rows: int) -> list[torch.Tensor]:
        """One ``(rows, O_k)`` buffer per layer."""
        return [torch.empty(rows, m.out_features) for m in self.layers]

    @torch.no_grad()
    def forward(self, x: torch.Tensor, buffers: list[torch.Tensor]) -> list[torch.Tensor]:
        """``[x, h_1, ..., h_K]`` with ``h_k`` written into ``buffers[k - 1]``: the kernels of ``net(x)``."""
        h = [x]
        for k, m in enumerate(self.layers):
            h.append(torch.addmm(m.bias, h[-1], m.weight.t(), out=buffers[k][:len(x)]))
            if k < len(self.layers) - 1:
                torch.relu_(h[-1])
        return h

    @torch.no_grad()
    def __call__(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Write ``dL/dW_k``, ``dL/db_k`` into the parameters' ``.grad``; return ``L`` (0-d)."""
        n, last = len(x), len(self.layers) - 1
        h = self.forward(x, self.h)
        loss = nn.functional.mse_loss(h[-1], t)
        g = torch.sub(h[-1], t, out=self.g[last][:n]).mul_(2 / h[-1].numel())
        for k in range(last, -1, -1):
            m = self.layers[k]
            torch.mm(g.t(), h[k], out=m.weight.grad)
            torch.sum(g, 0, out=m.bias.grad)
            if k:
                g = torch.mm(g, m.weight, out=self.g[k - 1][:n])
                torch.ops.aten.threshold_backward.grad_input(g, h[k], 0, grad_input=g)
        return loss


def train_mlp(inputs: np.ndarray, targets: np.ndarray, config: TrainConfig = TrainConfig(), *, seed: int = 0,
              val_inputs: np.ndarray | None = None, val_targets: np.ndarray | None = None,
              progress: bool = False) -> tuple[MLPPredictor, TrainResult]:
    """Train the paper's MLP on windows ``inputs: (S, H, F)`` and velocities ``targets: (S, N, 2)``;
    ``seed`` draws the initial weights and the mini-batches' order."""
    seed = check_positive_int(seed, "seed", minimum=0)
    inputs = as_array(inputs, "inputs", ndim=3)
    targets = as_array(targets, "targets", ndim=3)
    if targets.shape[0] != inputs.shape[0] or targets.shape[2] != 2:
        raise ShapeError(f"targets must have shape ({inputs.shape[0]}, N, 2); got {targets.shape}")
    if inputs.shape[0] == 0:
        raise ConfigError("inputs must hold at least one training sample; got 0")
    samples, history, features = inputs.shape
    x = inputs.reshape(samples, -1)
    t = targets.reshape(samples, -1)
    x_mean, x_std = _standardise(x)
    t_mean, t_std = _standardise(t)
    model = MLPPredictor(history=history, features=features, agents=targets.shape[1], hidden=config.hidden,
                         input_mean=x_mean, input_std=x_std, target_mean=t_mean, target_std=t_std)
    xt, tt = _scaled(x, x_mean, x_std), _scaled(t, t_mean, t_std)
    has_val = val_inputs is not None and val_targets is not None
    if has_val:
        xv = _scaled(val_inputs.reshape(len(val_inputs), -1), x_mean, x_std)
        tv = _scaled(val_targets.reshape(len(val_targets), -1), t_mean, t_std)

    with torch.random.fork_rng():
        torch.manual_seed(seed)
        model.network = _MLP(history * features, config.hidden, 2 * targets.shape[1])
    net = model.network.train()
    generator = torch.Generator().manual_seed(seed)
    batch = min(config.batch_size, samples)
    backprop = _Backprop(net, batch)
    val_buffers = backprop.buffers(len(xv)) if has_val else None  # reused by every epoch's validation
    optim = torch.optim.Adam(net.parameters(), lr=config.lr)
    sched = torch.optim.lr_scheduler.StepLR(optim, step_size=config.lr_step_epochs, gamma=config.lr_gamma)
    loss_fn = nn.MSELoss()
    train_curve, val_curve = [], []
    start = time.perf_counter()
    from tqdm.auto import trange

    # each mini-batch gathered into the same two buffers (a shuffled copy of the whole set would
    # hold its GB beside the set at 9 agents; the time is the same)
    xs, ts = torch.empty(batch, xt.shape[1]), torch.empty(batch, tt.shape[1])
    for _ in trange(config.epochs, desc="train", disable=not progress, leave=False):
        order = torch.randperm(samples, generator=generator)
        total = 0.0
        for i in range(0, samples, config.batch_size):
            rows = order[i:i + config.batch_size]
            xb = torch.index_select(xt, 0, rows, out=xs[:len(rows)])
            tb = torch.index_select(tt, 0, rows, out=ts[:len(rows)])
            loss = backprop(xb, tb)
            optim.step()
            total += loss.item() * len(xb)
        sched.step()
        train_curve.append(total / samples)
        if has_val:
            val_curve.append(float(loss_fn(backprop.forward(xv, val_buffers)[-1], tv)))
    net.eval()
    model.invalidate()
    return model, TrainResult(train_curve, val_curve, time.perf_counter() - start, samples)


