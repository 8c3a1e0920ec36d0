"""Pipeline configuration: TOML files (``configs/paper.toml``, ``configs/quick.toml``)."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any

from . import narx
from .mcmc import MCMCConfig


@dataclass
class DoeConfig:
    n_experiments: int = 4000
    duration_s: float = 100.0
    dt_s: float = 1.0
    q_g_bounds_slpm: list[float] = field(default_factory=lambda: [1.0, 5.0])
    p_pump_bounds_bar: list[float] = field(default_factory=lambda: [1.3, 4.0])
    v_o: list[float] = field(default_factory=lambda: [0.8, 0.4, 0.6])
    sensor_noise: bool = True


@dataclass
class ModelConfig:
    targets: str = "measured"
    """What the networks predict: ``measured`` (Q_l,i and P_rh,i from the rig's sensors, the
    default twin) or ``holdups`` (the paper's m_g,i and m_l,i, simulator states no sensor
    reads: for fidelity studies on simulated data, never served online)."""


@dataclass
class RankConfig:
    max_lag: int = 5
    rows: int = 100_000


@dataclass
class LipschitzConfig:
    n_a_max: int = 7
    n_b_max: int = 4
    rows: int = 1500
    p_frac: float = 0.02
    tol: float = 0.1
    n_a: int = 0
    """Override of the chosen N_a for the later stages (0: use the Lipschitz choice)."""
    n_b: int = 0
    per_network: bool = False
    """Each network takes the orders the index chose for its own target (false: the largest
    over all networks, for every network, as the paper's one structure)."""


@dataclass
class HyperbandConfig:
    enabled: bool = True
    max_epochs: int = 27
    budget_epochs: int = 270
    rows: int = 40_000
    batch_size: int = 1024
    max_layers: int = 4
    max_units: int = 100
    """Caps on the paper's space (1-4 layers, 20-100 units); the quick config lowers them."""
    activations: list[str] = field(default_factory=lambda: ["relu", "tanh"])
    """The activations searched (the paper's two by default)."""
    hidden: list[int] = field(default_factory=lambda: [60])
    """Used when Hyperband is disabled."""
    activation: str = "relu"
    lr: float = 1e-2


@dataclass
class TrainConfig:
    epochs: int = 60
    patience: int = 8
    batch_size: int = 1024
    split: list[float] = field(default_factory=lambda: [0.7, 0.15, 0.15])
    max_train_rows: int = 0
    """0: all rows of the training experiments."""


@dataclass
class BandConfig:
    target_coverage: float = 0.99
    kind: str = "minmax"
    lower_q: float = 0.025
    upper_q: float = 0.975
    levels: list[float] = field(default_factory=lambda: [0.99, 0.995, 0.999, 0.9995, 0.9999])
    """Coverage levels whose noise_k the band stage also records (provenance ``band.levels``),
    so that the false-alarm analysis can compare band levels."""
    max_rows: int = 10_000
    """Rows (random, seeded) of the validation and test splits used for bands and reduction:
    K members x rows predictions per network is the cost of these stages."""


@dataclass
class ReduceConfig:
    ks: list[int] = field(default_factory=lambda: [5, 10, 20, 40, 60, 80, 100, 150, 200, 300, 400, 600, 800])
    width_keep: float = 0.9
    coverage_tol: float = 0.005
    """K' keeps the coverage when it is at least target_coverage - coverage_tol (noise_k is
    calibrated on the full ensemble, so any subset sits just below the target)."""
    safety: float = 0.25
    repeats: int = 5


@dataclass
class ExportConfig:
    dtype: str = "float32"
    version: int = 1
    file: str = "posterior.safetensors"


@dataclass
class Config:
    name: str = "paper"
    seed: int = 0
    torch_threads: int = 1
    """1 by default: on a shared 2-core machine torch's second OpenMP thread spin-waits and
    made a training step 18x slower (581 vs 32 ms) under load; raise it on a free machine."""
    workers: int = 2
    """Processes for the mcmc stage, each sampling whole networks (the six are independent):
    2 uses both cores of the target machine with ``torch_threads = 1`` each; 1 samples them in
    this process, one after another. The draws do not depend on it (one seed per network)."""
    model: ModelConfig = field(default_factory=ModelConfig)
    doe: DoeConfig = field(default_factory=DoeConfig)
    rank: RankConfig = field(default_factory=RankConfig)
    lipschitz: LipschitzConfig = field(default_factory=LipschitzConfig)
    hyperband: HyperbandConfig = field(default_factory=HyperbandConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    mcmc: MCMCConfig = field(default_factory=MCMCConfig)
    band: BandConfig = field(default_factory=BandConfig)
    reduce: ReduceConfig = field(default_factory=ReduceConfig)
    export: ExportConfig = field(default_factory=ExportConfig)


def _fill(obj: Any, table: dict[str, Any], where: str) -> None:
    known = {f.name: f for f in fields(obj)}
    for key, value in table.items():
        if key not in known:
            raise ValueError(f"{where}: unknown field {key!r} (known: {', '.join(sorted(known))})")
        cur = getattr(obj, key)
        if hasattr(cur, "__dataclass_fields__"):
            if not isinstance(value, dict):
                raise ValueError(f"{where}.{key}: expected a table")
            _fill(cur, value, f"{where}.{key}")
            continue
        if isinstance(cur, bool) and not isinstance(value, bool):
            raise ValueError(f"{where}.{key}: expected true/false, got {value!r}")
        if isinstance(cur, (int, float)) and not isinstance(cur, bool):
            if not isinstance(value, (int, float)) or isinstance(value, bool):
                raise ValueError(f"{where}.{key}: expected a number, got {value!r}")
            value = type(cur)(value) if not (isinstance(cur, int) and isinstance(value, float)) else value
        if isinstance(cur, list) and not isinstance(value, list):
            raise ValueError(f"{where}.{key}: expected a list, got {value!r}")
        setattr(obj, key, value)


def load(path: str | Path) -> Config:
    """Read a config file; a bare name (``quick``, ``paper``) means the packaged one."""
    p = Path(path)
    if (
        not p.exists()
        and p.suffix == ""
        and (resources.files("offline_train") / "configs" / f"{p.name}.toml").is_file()
    ):
        text = (resources.files("offline_train") / "configs" / f"{p.name}.toml").read_text()
        where = f"configs/{p.name}.toml"
    else:
        text = p.read_text()
        where = str(p)
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{where}: {e}") from e
    cfg = Config()
    _fill(cfg, table, where)
    if cfg.workers < 1:
        raise ValueError(f"{where}: workers must be >= 1, got {cfg.workers}")
    cfg.mcmc.validate()
    try:
        narx.gaslift_targets(cfg.model.targets)
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from e
    return cfg
