"""NARX regressors, scalers and the batched MLP shared by training, MCMC, bands and export.

Sample timing follows docs/CONTRACTS.md: row ``k`` of an experiment holds the state at ``t_k``
and the inputs applied over ``[t_k, t_k+1)``, so the regressors of ``y(k)`` are inputs and
outputs at lags ``>= 1``.  Regressors never reach across an experiment boundary: experiments
are the unit of the train/validation/test split, and a lag into another experiment would leak
data between splits.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

N_WELLS = 3


@dataclass(frozen=True)
class Regressor:
    """One regressor variable (a CONTRACTS.md name) and the lags it enters with."""

    var: str
    lags: tuple[int, ...]

    def to_json(self) -> dict[str, object]:
        return {"var": self.var, "lags": list(self.lags)}


@dataclass
class NetSpec:
    """Everything the twin needs to evaluate one MISO network, as written to the posterior."""

    name: str
    target: str
    regressors: list[Regressor]
    hidden: list[int]
    activation: str = "relu"
    x_mean: np.ndarray = field(default_factory=lambda: np.zeros(0))
    x_std: np.ndarray = field(default_factory=lambda: np.ones(0))
    y_mean: float = 0.0
    y_std: float = 1.0
    noise_std: float = 0.0

    @property
    def n_inputs(self) -> int:
        return sum(len(r.lags) for r in self.regressors)

    @property
    def layer_sizes(self) -> list[int]:
        return [self.n_inputs, *self.hidden, 1]

    def to_json(self) -> dict[str, object]:
        return {
            "name": self.name,
            "target": self.target,
            "activation": self.activation,
            "hidden": list(self.hidden),
            "regressors": [r.to_json() for r in self.regressors],
            "x_mean": [float(v) for v in self.x_mean],
            "x_std": [float(v) for v in self.x_std],
            "y_mean": float(self.y_mean),
            "y_std": float(self.y_std),
            "noise_std": float(self.noise_std),
        }

    @classmethod
    def from_json(cls, d: Mapping[str, object]) -> NetSpec:
        regs = [
            Regressor(str(r["var"]), tuple(int(v) for v in r["lags"]))  # type: ignore[index]
            for r in d["regressors"]  # type: ignore[union-attr]
        ]
        return cls(
            name=str(d["name"]),
            target=str(d["target"]),
            regressors=regs,
            hidden=[int(h) for h in d["hidden"]],  # type: ignore[union-attr]
            activation=str(d["activation"]),
            x_mean=np.asarray(d["x_mean"], dtype=np.float64),
            x_std=np.asarray(d["x_std"], dtype=np.float64),
            y_mean=float(d["y_mean"]),  # type: ignore[arg-type]
            y_std=float(d["y_std"]),  # type: ignore[arg-type]
            noise_std=float(d["noise_std"]),  # type: ignore[arg-type]
        )


def well_var(i: int, short: str) -> str:
    return f"well{i}.{short}"


# What each kind of twin predicts, per well (CONTRACTS.md short names, without ``well{i}.``).
# ``measured`` is the default twin: the rig's own sensors FI10i (Q_l) and PI10i (P_rh).
# ``holdups`` is the paper's twin (m_g, m_l): the simulator's states, which no sensor
# measures, kept for fidelity studies on simulated data only.
TARGET_KINDS: dict[str, tuple[tuple[str, str], ...]] = {
    "measured": (("q_l", "q_l_lpm"), ("p_rh", "p_rh_bar")),
    "holdups": (("m_g", "m_g_kg"), ("m_l", "m_l_kg")),
}


def _kind(kind: str) -> tuple[tuple[str, str], ...]:
    try:
        return TARGET_KINDS[kind]
    except KeyError:
        raise ValueError(f"model.targets must be one of {', '.join(TARGET_KINDS)}, got {kind!r}") from None


def gaslift_regressors(well: int, n_a: int, n_b: int, kind: str = "measured") -> list[Regressor]:
    """DESIGN.md's MISO structure: Q_g,i and P_pump at lags 1..N_a, the well's outputs at 1..N_b.

    The outputs are those of ``kind``: measured Q_l,i and P_rh,i (noisy, as the sensors read
    them) by default, or the paper's holdups m_g,i and m_l,i.
    """
    ua = tuple(range(1, n_a + 1))
    yb = tuple(range(1, n_b + 1))
    return [
        Regressor(well_var(well, "q_g_slpm"), ua),
        Regressor("p_pump_bar", ua),
        *(Regressor(well_var(well, var), yb) for _, var in _kind(kind)),
    ]


def gaslift_targets(kind: str = "measured") -> list[tuple[str, str, int]]:
    """(network name, target variable, well) for the six networks, in file order."""
    return [(f"well{i}.{short}", well_var(i, var), i) for i in range(1, N_WELLS + 1) for short, var in _kind(kind)]


def experiment_positions(exp: np.ndarray) -> np.ndarray:
    """Position of each row inside its experiment; rows of one experiment must be contiguous."""
    exp = np.asarray(exp)
    if exp.ndim != 1:
        raise ValueError(f"experiment ids must be 1-D, got shape {exp.shape}")
    starts = np.flatnonzero(np.r_[True, exp[1:] != exp[:-1]])
    if len(np.unique(exp[starts])) != len(starts):
        raise ValueError("rows of each experiment must be contiguous (sort by experiment, then t_s)")
    lengths = np.diff(np.r_[starts, len(exp)])
    return np.arange(len(exp)) - np.repeat(starts, lengths)


def build_xy(
    data: Mapping[str, np.ndarray],
    exp: np.ndarray,
    regressors: Sequence[Regressor],
    target: str | None,
    rows: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Regressor matrix (CONTRACTS.md column order), target vector and the row index used.

    ``rows`` restricts to a subset of rows (e.g. one split); rows whose lags would leave their
    experiment are dropped.
    """
    for r in regressors:
        if r.var not in data:
            raise KeyError(f"regressor variable {r.var!r} is not a dataset column")
        if not r.lags or min(r.lags) < 1:
            raise ValueError(f"regressor {r.var!r}: lags must be >= 1, got {r.lags}")
    if target is not None and target not in data:
        raise KeyError(f"target {target!r} is not a dataset column")
    max_lag = max(max(r.lags) for r in regressors)
    pos = experiment_positions(exp)
    idx = np.flatnonzero(pos >= max_lag)
    if rows is not None:
        idx = np.intersect1d(idx, rows)
    cols = [np.asarray(data[r.var], dtype=np.float64)[idx - lag] for r in regressors for lag in r.lags]
    x = np.stack(cols, axis=1) if cols else np.zeros((len(idx), 0))
    y = None if target is None else np.asarray(data[target], dtype=np.float64)[idx]
    return x, y, idx


def split_experiments(
    exp_ids: np.ndarray, fractions: Sequence[float], seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Shuffle the distinct experiment ids and cut them into train/validation/test sets."""
    if len(fractions) != 3 or abs(sum(fractions) - 1.0) > 1e-9 or min(fractions) <= 0:
        raise ValueError(f"split fractions must be three positive numbers summing to 1, got {fractions}")
    ids = np.unique(exp_ids)
    if len(ids) < 3:
        raise ValueError(f"need at least 3 experiments to split, got {len(ids)}")
    rng = np.random.default_rng(seed)
    ids = rng.permutation(ids)
    n_tr = max(1, round(fractions[0] * len(ids)))
    n_va = max(1, round(fractions[1] * len(ids)))
    n_tr = min(n_tr, len(ids) - 2)
    n_va = min(n_va, len(ids) - n_tr - 1)
    return np.sort(ids[:n_tr]), np.sort(ids[n_tr : n_tr + n_va]), np.sort(ids[n_tr + n_va :])


# ----------------------------------------------------------------------------------------
# Batched MLP: K parameter sets evaluated at once, the layout of the posterior file.


def param_shapes(sizes: Sequence[int]) -> list[tuple[str, tuple[int, ...]]]:
    """Names and per-sample shapes of the tensors of an MLP with layer sizes ``sizes``.

    The last layer is stored as ``w{L} [n_{L-1}]`` and ``b{L} []`` (CONTRACTS.md), so a flat
    parameter vector and the file agree element by element.
    """
    n_layers = len(sizes) - 1
    out: list[tuple[str, tuple[int, ...]]] = []
    for layer in range(1, n_layers + 1):
        n_in, n_out = sizes[layer - 1], sizes[layer]
        if layer < n_layers:
            out.append((f"w{layer}", (n_out, n_in)))
            out.append((f"b{layer}", (n_out,)))
        else:
            out.append((f"w{layer}", (n_in,)))
            out.append((f"b{layer}", ()))
    return out


def n_params(sizes: Sequence[int]) -> int:
    return sum(int(np.prod(s)) for _, s in param_shapes(sizes))


def unflatten(theta: torch.Tensor, sizes: Sequence[int]) -> dict[str, torch.Tensor]:
    """``theta [K, P]`` -> named tensors ``[K, *shape]`` (views, no copy)."""
    out = {}
    off = 0
    for name, shape in param_shapes(sizes):
        n = int(np.prod(shape))
        out[name] = theta[:, off : off + n].reshape(theta.shape[0], *shape)
        off += n
    if off != theta.shape[1]:
        raise ValueError(f"parameter vector has {theta.shape[1]} entries, layer sizes {list(sizes)} need {off}")
    return out


def flatten(params: Mapping[str, torch.Tensor], sizes: Sequence[int]) -> torch.Tensor:
    parts = []
    for name, shape in param_shapes(sizes):
        t = params[name]
        k = t.shape[0]
        if tuple(t.shape[1:]) != shape:
            raise ValueError(f"tensor {name}: expected shape [K, {', '.join(map(str, shape))}], found {list(t.shape)}")
        parts.append(t.reshape(k, -1))
    return torch.cat(parts, dim=1)


def _act(name: str):
    if name == "relu":
        return torch.relu
    if name == "tanh":
        return torch.tanh
    raise ValueError(f"activation must be 'relu' or 'tanh', got {name!r}")


def mlp_forward(theta: torch.Tensor, x: torch.Tensor, sizes: Sequence[int], activation: str) -> torch.Tensor:
    """Evaluate K networks on the same scaled inputs: ``theta [K, P]``, ``x [N, I]`` -> ``[K, N]``."""
    p = unflatten(theta, sizes)
    act = _act(activation)
    n_layers = len(sizes) - 1
    h = x.unsqueeze(0).expand(theta.shape[0], -1, -1)  # [K, N, I]
    for layer in range(1, n_layers):
        h = act(torch.baddbmm(p[f"b{layer}"].unsqueeze(1), h, p[f"w{layer}"].transpose(1, 2)))
    w_last, b_last = p[f"w{n_layers}"], p[f"b{n_layers}"]
    return torch.bmm(h, w_last.unsqueeze(2)).squeeze(2) + b_last.unsqueeze(1)


class MisoMLP(torch.nn.Module):
    """Plain torch MLP used for training; its parameters flatten to the posterior layout."""

    def __init__(self, n_in: int, hidden: Sequence[int], activation: str) -> None:
        super().__init__()
        self.sizes = [n_in, *hidden, 1]
        self.activation = activation
        _act(activation)
        layers: list[torch.nn.Module] = []
        for a, b in zip(self.sizes[:-2], self.sizes[1:-1], strict=True):
            layers.append(torch.nn.Linear(a, b))
            layers.append(torch.nn.ReLU() if activation == "relu" else torch.nn.Tanh())
        layers.append(torch.nn.Linear(self.sizes[-2], 1))
        self.net = torch.nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x).squeeze(-1)

    def flat(self) -> torch.Tensor:
        """Parameters as one ``[1, P]`` vector in posterior order."""
        linears = [m for m in self.net if isinstance(m, torch.nn.Linear)]
        parts = []
        for i, lin in enumerate(linears):
            if i < len(linears) - 1:
                parts += [lin.weight.reshape(-1), lin.bias.reshape(-1)]
            else:
                parts += [lin.weight.reshape(-1), lin.bias.reshape(-1)]
        return torch.cat(parts).detach().unsqueeze(0).clone()


def fit_scaler(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std per column; a constant column gets std 1 so scaling stays finite."""
    mean = a.mean(axis=0)
    std = a.std(axis=0)
    std = np.where(std > 1e-12 * np.maximum(1.0, np.abs(mean)), std, 1.0)
    return mean, std
