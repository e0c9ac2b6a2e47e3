"""The PyTorch reference of the BiRAE architecture, timed beside the JAX model by `imupose bench`.

Same network as `imupose.network.model` (Dense + ReLU + dropout -> 2-layer bidirectional `torch.nn.LSTM` ->
mean and softplus sigma heads), same loss (eq. 6) and optimiser (Adam, global-norm clipping 1), in float32
or under `torch.autocast("cpu", dtype=torch.bfloat16)` (what a PyTorch user on a CPU with bf16 matrix units
runs: the Linear layers and oneDNN's LSTM take bf16 inputs; weights, gradients, loss and Adam stay float32).
Imported only when PyTorch is installed (`pip install -e ".[bench]"`).
"""

from __future__ import annotations

import time

import numpy as np


def _torch():
    try:
        import torch
    except ImportError:
        return None
    return torch


def available() -> bool:
    return _torch() is not None


def build(input_dim: int, dense: int, hidden: int, num_layers: int, output_dim: int, dropout: float):
    """Returns the reference `torch.nn.Module`."""
    torch = _torch()
    nn = torch.nn

    class BiRAE(nn.Module):
        def __init__(self):
            super().__init__()
            self.dense = nn.Linear(input_dim, dense)
            self.drop = nn.Dropout(dropout)
            self.lstm = nn.LSTM(dense, hidden, num_layers=num_layers, bidirectional=True, batch_first=True)
            self.mean = nn.Linear(2 * hidden, output_dim)
            self.sigma = nn.Linear(2 * hidden, output_dim)

        def forward(self, x):
            h = self.drop(torch.relu(self.dense(x)))
            h, _ = self.lstm(h)
            return self.mean(h), nn.functional.softplus(self.sigma(h)) + 1e-3

    return BiRAE()


def num_params(module) -> int:
    return int(sum(p.numel() for p in module.parameters()))


def time_train_and_forward(
    *, batch: int, frames: int, input_dim: int, dense: int, hidden: int, num_layers: int,
    output_dim: int, dropout: float, repeats: int, warmup: int = 1, threads: int | None = None,
    bf16_autocast: bool = False,
) -> dict:
    """Median seconds of one train step and one no-grad forward pass, on random data.

    With `bf16_autocast` both run under `torch.autocast("cpu", dtype=torch.bfloat16)` (the loss is computed
    in float32 outside it) and the keys are `torch_bf16_train_step_s`, `torch_bf16_forward_s`; otherwise
    `torch_train_step_s`, `torch_forward_s` (float32). Also `torch_version`, `torch_threads`, `torch_params`.
    """
    torch = _torch()
    previous = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        return _time(torch, batch, frames, input_dim, dense, hidden, num_layers, output_dim, dropout, repeats, warmup,
                     bf16_autocast)
    finally:
        torch.set_num_threads(previous)


def _time(torch, batch, frames, input_dim, dense, hidden, num_layers, output_dim, dropout, repeats, warmup,
          bf16_autocast=False):
    torch.manual_seed(0)
    model = build(input_dim, dense, hidden, num_layers, output_dim, dropout)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    x = torch.randn(batch, frames, input_dim)
    y = torch.randn(batch, frames, output_dim)

    def run_model():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16_autocast):
            mu, sigma = model(x)
        return mu.float(), sigma.float()

    def step():
        model.train()
        opt.zero_grad(set_to_none=True)
        mu, sigma = run_model()
        # eq. 6: sum over frames and components, mean over the batch.
        loss = (((y - mu) / sigma) ** 2 + 2 * torch.log(sigma)).sum(dim=(1, 2)).mean()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        return loss.item()

    def forward():
        model.eval()
        with torch.no_grad():
            mu, _ = run_model()
        return mu

    for _ in range(warmup):
        step()
        forward()
    train_t, fwd_t = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        step()
        train_t.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        forward()
        fwd_t.append(time.perf_counter() - t0)
    prefix = "torch_bf16" if bf16_autocast else "torch"
    return {
        "torch_version": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "torch_params": num_params(model),
        f"{prefix}_train_step_s": float(np.median(train_t)),
        f"{prefix}_forward_s": float(np.median(fwd_t)),
    }
