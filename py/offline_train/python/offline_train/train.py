"""Training of one MISO NARX network in torch (Adam on scaled MSE, early stopping)."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from .narx import MisoMLP
from .progress import tick


@dataclass
class TrainResult:
    model: MisoMLP
    train_loss: list[float] = field(default_factory=list)
    val_loss: list[float] = field(default_factory=list)
    best_epoch: int = 0


class Trainer:
    """Epoch-by-epoch training so that Hyperband can stop a configuration early."""

    def __init__(
        self,
        x_tr: np.ndarray,
        y_tr: np.ndarray,
        x_va: np.ndarray,
        y_va: np.ndarray,
        hidden: Sequence[int],
        activation: str,
        lr: float,
        batch_size: int = 1024,
        seed: int = 0,
    ) -> None:
        torch.manual_seed(seed)
        self.gen = torch.Generator().manual_seed(seed)
        self.x_tr = torch.as_tensor(x_tr, dtype=torch.float32)
        self.y_tr = torch.as_tensor(y_tr, dtype=torch.float32)
        self.x_va = torch.as_tensor(x_va, dtype=torch.float32)
        self.y_va = torch.as_tensor(y_va, dtype=torch.float32)
        self.model = MisoMLP(self.x_tr.shape[1], list(hidden), activation)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=lr)
        # Halve the rate when validation stalls: a 1e-1 start (in the paper's space) then
        # still ends with fine steps.
        self.sched = torch.optim.lr_scheduler.ReduceLROnPlateau(self.opt, factor=0.5, patience=3)
        self.batch_size = batch_size
        self.result = TrainResult(self.model)
        self._best_state: dict[str, torch.Tensor] | None = None
        self._best = float("inf")

    def epoch(self) -> float:
        tick()
        self.model.train()
        n = self.x_tr.shape[0]
        perm = torch.randperm(n, generator=self.gen)
        tot = 0.0
        for s in range(0, n, self.batch_size):
            idx = perm[s : s + self.batch_size]
            self.opt.zero_grad(set_to_none=True)
            loss = torch.mean((self.model(self.x_tr[idx]) - self.y_tr[idx]) ** 2)
            loss.backward()
            self.opt.step()
            tot += float(loss.detach()) * len(idx)
        val = self.val_loss()
        if not np.isfinite(val):
            val = float("inf")
        self.sched.step(val)
        self.result.train_loss.append(tot / n)
        self.result.val_loss.append(val)
        if val < self._best:
            self._best = val
            self.result.best_epoch = len(self.result.val_loss) - 1
            self._best_state = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
        return val

    @torch.no_grad()
    def val_loss(self) -> float:
        self.model.eval()
        return float(torch.mean((self.model(self.x_va) - self.y_va) ** 2))

    def curve(self, epochs: int) -> Iterator[float]:
        for _ in range(epochs):
            yield self.epoch()

    def fit(self, epochs: int, patience: int = 10) -> TrainResult:
        for _ in range(epochs):
            self.epoch()
            if len(self.result.val_loss) - 1 - self.result.best_epoch >= patience:
                break
        self.restore_best()
        return self.result

    def restore_best(self) -> None:
        if self._best_state is not None:
            self.model.load_state_dict(self._best_state)
