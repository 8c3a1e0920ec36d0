"""``python -m offline_train serve``: the online-learning service of the paper's cognitive loop.

The twin asks for online learning on ``gaslift/<site>/twin/retrain``; the service answers with
a new posterior pushed to ``twin/posterior`` (the same queryable ``push`` uses) and reports
what it does on ``trainer/status``.  Per request, for each requested well:

1. data: an offline DoE at the requested state through the plant model (the extension's
   ``simulate_batch``, as the ``doe`` stage), or the inline process data (one long
   experiment, cut into blocks so that the train/validation split is by block);
2. transfer learning: the serving posterior's mean network (mean over K of each tensor)
   fine-tuned with the ``train`` stage's Trainer, the spec's scalers kept so that the twin's
   spec stays compatible;
3. the ``mcmc`` stage's sampler around the fine-tuned weights for K draws, K that of the
   serving posterior (every network of a file has the same K);
4. ``noise_std`` recalibrated on the validation data to the band stage's coverage, with the
   file's ``band.noise_k`` (shared by all networks) left alone.

Networks of wells not requested keep their tensors byte for byte and their spec entries.
The service holds one zenoh session; zenoh's callbacks only queue, the main thread trains.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import signal
import sys
import threading
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import scipy.stats
import torch
from safetensors.numpy import load as st_load
from safetensors.numpy import save as st_save
from tqdm.auto import tqdm

from . import band as bandmod
from . import bus, doe, export, freerun, mcmc, narx, progress
from .config import BandConfig, _fill
from .msgs import (
    WELL_FIELDS,
    DoeRequest,
    Meas,
    MessageError,
    OfflineDoe,
    ProcessData,
    RetrainRequest,
    TrainerStatus,
    request_id_of,
)
from .train import Trainer

# ---------------------------------------------------------------------------------------
# Settings (configs/online.toml)


@dataclass
class FinetuneConfig:
    epochs: int = 40
    patience: int = 6
    lr: float = 1e-3
    batch_size: int = 512
    min_steps: int = 2000
    """At least this many Adam steps: a small dataset (process data) gets more epochs."""
    val_fraction: float = 0.2
    max_train_rows: int = 0


@dataclass
class ProcessConfig:
    block_samples: int = 200


@dataclass
class OnlineBandConfig:
    target_coverage: float = 0.0
    """0: the serving posterior's own calibration target (provenance), else the band stage's."""
    calibrate_on_focus: bool = True
    """Calibrate noise_std on the focused DoE's validation experiments (those at the pump
    pressure the plant runs at) rather than on all of them: the band is a statement about the
    plant where it runs, and a design's far corner (a well at full opening and 3.9 bar, whose
    one-step error is 20-70 times the rest) otherwise sets one width for everywhere (issue #31)."""
    calibration_confidence: float = 0.9
    """noise_std is calibrated so that the band's coverage reaches its level with this
    probability given how few calibration rows there are (a binomial tolerance bound,
    :func:`tolerance_level`), not merely on these rows: a retraining on little data gets a
    wider band, which narrows as the rows grow. 0: the empirical level (the band covers these
    rows, and nothing is said of the next ones)."""
    max_noise_over_typical: float = 4.0
    """The acceptance check: a network whose calibrated noise_std is more than this many times
    the typical one-step error of its calibration data (the median over experiments of each
    one's RMS error) is refused, the request fails and the serving posterior stays. A Gaussian
    residual gives about 1; 0 turns the check off."""


@dataclass
class ServiceConfig:
    status_interval_s: float = 2.0
    """Seconds between ``ready`` messages while idle, and between ``progress`` heartbeats while
    a request trains (the twin gives a request up only when these stop showing progress)."""
    push_timeout_s: float = 30.0
    stage_delay_s: float = 0.0
    """A test aid: wait this long at every stage of a retraining, working as a trainer on a
    loaded host does (the heartbeats go on, the step count grows). 0 in service."""


def _online_mcmc_default() -> mcmc.MCMCConfig:
    return mcmc.MCMCConfig(
        n_samples=1500, burn_in=500, batch_size=512, jac_rows=1024, mode_iters=50, trace_points=50, keep=4
    )


@dataclass
class OnlineConfig:
    name: str = "online"
    seed: int = 0
    torch_threads: int = 1
    finetune: FinetuneConfig = field(default_factory=FinetuneConfig)
    mcmc: mcmc.MCMCConfig = field(default_factory=_online_mcmc_default)
    """``keep`` is not a setting here: it follows from the serving posterior's K."""
    process: ProcessConfig = field(default_factory=ProcessConfig)
    freerun: freerun.FreeRunConfig = field(default_factory=freerun.FreeRunConfig)
    band: OnlineBandConfig = field(default_factory=OnlineBandConfig)
    service: ServiceConfig = field(default_factory=ServiceConfig)
    steady_reference: bool = True
    """Ship the plant model's steady states at a focused DoE's state with the posterior
    (``steady_reference``), for the optimiser to centre the members on."""

    def validate(self, where: str) -> None:
        f = self.finetune
        if f.epochs < 1 or f.batch_size < 1 or f.patience < 1:
            raise ValueError(f"{where}: finetune.epochs, finetune.batch_size and finetune.patience must be >= 1")
        if not f.lr > 0:
            raise ValueError(f"{where}: finetune.lr must be positive, got {f.lr}")
        if not 0 < f.val_fraction < 1:
            raise ValueError(f"{where}: finetune.val_fraction must be in (0, 1), got {f.val_fraction}")
        fr = self.freerun
        if fr.method not in ("lbfgs", "adam"):
            raise ValueError(f"{where}: freerun.method must be 'lbfgs' or 'adam', got {fr.method!r}")
        if (
            min(
                fr.iters,
                fr.iters_settled,
                fr.patience,
                fr.check_every,
                fr.max_experiments,
                fr.min_focus_experiments,
                fr.pool_factor,
            )
            < 1
        ):
            raise ValueError(
                f"{where}: freerun.iters, freerun.iters_settled, freerun.patience, freerun.check_every, "
                "freerun.max_experiments, freerun.min_focus_experiments and freerun.pool_factor must be >= 1"
            )
        if not fr.lr > 0 or not fr.clip > 0:
            raise ValueError(f"{where}: freerun.lr and freerun.clip must be positive")
        if not (math.isfinite(fr.hold_step_slpm) and fr.hold_step_slpm > 0):
            raise ValueError(f"{where}: freerun.hold_step_slpm must be a finite number > 0, got {fr.hold_step_slpm}")
        if not 0 < fr.hold_share < 1:
            raise ValueError(f"{where}: freerun.hold_share must be in (0, 1), got {fr.hold_share}")
        if self.process.block_samples < 20:
            raise ValueError(f"{where}: process.block_samples must be >= 20, got {self.process.block_samples}")
        if not 0 <= self.band.calibration_confidence < 1:
            raise ValueError(
                f"{where}: band.calibration_confidence must be in [0, 1), got {self.band.calibration_confidence}"
            )
        if not 0 <= self.band.target_coverage < 1:
            raise ValueError(f"{where}: band.target_coverage must be in [0, 1), got {self.band.target_coverage}")
        m = self.band.max_noise_over_typical
        if not (math.isfinite(m) and (m == 0 or m >= 1)):
            raise ValueError(f"{where}: band.max_noise_over_typical must be 0 (off) or a finite number >= 1, got {m}")
        if not self.service.status_interval_s > 0 or not self.service.push_timeout_s > 0:
            raise ValueError(f"{where}: service.status_interval_s and service.push_timeout_s must be positive")
        if not (math.isfinite(self.service.stage_delay_s) and self.service.stage_delay_s >= 0):
            raise ValueError(
                f"{where}: service.stage_delay_s must be a finite number >= 0, got {self.service.stage_delay_s}"
            )
        try:
            dataclasses.replace(self.mcmc, keep=min(4, self.mcmc.n_samples - self.mcmc.burn_in)).validate()
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from e


def load_config(path: str | Path = "online") -> OnlineConfig:
    """Read the service's settings: a TOML file, or a packaged one by name (``online`` or
    ``online.toml``, ``quick`` = ``configs/online_quick.toml``); an unknown field is an error
    naming it."""
    p = Path(path)
    packaged = None
    # A bare name, or a packaged file's name (``online.toml``) that is not a file here.
    if not p.exists() and p.parent == Path(".") and p.suffix in ("", ".toml"):
        stem = p.stem if p.stem.startswith("online") else f"online_{p.stem}"
        res = resources.files("offline_train") / "configs" / f"{stem}.toml"
        if not res.is_file():
            raise FileNotFoundError(f"{path}: no such file, and no packaged online config configs/{stem}.toml")
        packaged = res
    if packaged is not None:
        text, where = packaged.read_text(), f"configs/{packaged.name}"
    else:
        if not p.is_file():
            raise FileNotFoundError(f"{p}: config file not found")
        text, where = p.read_text(), str(p)
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{where}: {e}") from e
    if "keep" in table.get("mcmc", {}):
        raise ValueError(
            f"{where}.mcmc.keep: not a setting here (the draws kept follow from the serving posterior's K)"
        )
    cfg = OnlineConfig()
    _fill(cfg, table, where)
    cfg.validate(where)
    return cfg


# ---------------------------------------------------------------------------------------
# Training data


@dataclass
class TrainingData:
    columns: dict[str, np.ndarray]
    """CONTRACTS.md names plus ``experiment`` (contiguous ids)."""
    description: str
    detail: dict[str, Any]


def doe_data(d: DoeRequest, dt_s: float) -> TrainingData:
    """The requested DoE through the plant model; experiments leaving the envelope dropped."""
    if d.v_o is None:
        raise ValueError(
            "data.doe.v_o is null: the trainer simulates its own copy of the plant model and needs the openings "
            "of the requested state (3 values)"
        )
    v0 = np.asarray(d.v_o, dtype=np.float64)
    if v0.shape != (narx.N_WELLS,):
        raise ValueError(f"data.doe.v_o: expected {narx.N_WELLS} openings, got {len(d.v_o)}")
    v_end = None if d.v_o_end is None else np.asarray(d.v_o_end, dtype=np.float64)
    if v_end is not None and v_end.shape != (narx.N_WELLS,):
        raise ValueError(f"data.doe.v_o_end: expected {narx.N_WELLS} openings, got {len(d.v_o_end or [])}")
    for name, v in (("v_o", v0), ("v_o_end", v_end)):
        if v is not None and not ((v > 0) & (v <= 1)).all():
            raise ValueError(f"data.doe.{name}: openings must be in (0, 1], got {v.tolist()}")
    if d.n_experiments < 2:
        raise ValueError(f"data.doe.n_experiments must be >= 2, got {d.n_experiments}")
    extra = 0 if v_end is None else 1
    n_focus = 0 if d.focus is None else round(d.focus.share * d.n_experiments)
    if n_focus == 1 or d.n_experiments - n_focus == 1:
        raise ValueError(
            f"data.doe.focus.share: {d.focus.share if d.focus else 0} of {d.n_experiments} experiments leaves a "
            "Latin hypercube of one experiment"
        )
    # The focused experiments are a Latin hypercube of their own over the narrower pump range:
    # what the optimiser reads (the steady state at the pump pressure the plant runs at) must
    # be right, and the rest keeps the retrained networks good over the whole range.
    parts = []
    if n_focus:
        parts.append(doe.lhs_design(n_focus, d.q_g_slpm, d.focus.p_pump_bar, d.seed, extra_dims=extra))
    if d.n_experiments - n_focus:
        parts.append(doe.lhs_design(d.n_experiments - n_focus, d.q_g_slpm, d.p_pump_bar, d.seed + 1, extra_dims=extra))
    design = np.concatenate(parts)
    if v_end is None:
        v = v0
    else:
        # One more LHS dimension: where along the degradation each experiment sits.
        v = v0 + design[:, 4:5] * (v_end - v0)
        design = design[:, :4]
    # Noise streams are per seed (a u64 on the bus) and experiment: fold into what simulate
    # multiplies up without overflowing the extension's u64.
    # The requester's physics file (its fitted parameters and sensor noise), not the trainer's
    # own idea of the plant.
    data = doe.simulate(design, v, d.experiment_s, dt_s, d.noise, d.seed % 2**32, physics_toml=d.physics)
    bad = doe.unphysical_experiments(data)
    if len(bad):
        data = doe.drop_experiments(data, bad)
    if len(np.unique(data["experiment"])) < 2:
        raise ValueError(f"data.doe: only {len(np.unique(data['experiment']))} experiment(s) left in the envelope")
    along = "" if v_end is None else f" .. {v_end.tolist()} (drawn per experiment)"
    around = "" if d.focus is None or d.focus.p_pump_now_bar is None else f" around {d.focus.p_pump_now_bar:.3f}"
    focus = "" if not n_focus else f" ({n_focus} of them in {list(d.focus.p_pump_bar)} bar{around})"
    desc = (
        f"plant_sim LHS {d.n_experiments} x {d.experiment_s} s at v_o {v0.tolist()}{along}, "
        f"Q_g {list(d.q_g_slpm)} sL/min, P_pump {list(d.p_pump_bar)} bar{focus}, seed {d.seed}, "
        f"noise {'on' if d.noise else 'off'}, physics {'of the request' if d.physics else 'nominal'}; "
        f"{len(bad)} experiment(s) dropped"
    )
    detail = {
        "mode": "offline_doe",
        "doe_request_id": d.request_id,
        "n_experiments": d.n_experiments,
        "experiment_s": d.experiment_s,
        "v_o": v0.tolist(),
        "v_o_end": None if v_end is None else v_end.tolist(),
        "seed": d.seed,
        "noise": d.noise,
        "dropped_experiments": bad.tolist(),
        "physics": "request" if d.physics else "nominal",
        "focus": None if d.focus is None else d.focus.to_json(),
        "rows": len(data["experiment"]),
    }
    return TrainingData(data, desc, detail)


def hold_data(d: DoeRequest, dt_s: float, step_slpm: float, first_id: int) -> tuple[dict[str, np.ndarray], dict]:
    """Hold experiments for the free run of a focused DoE at one opening (``d.v_o``).

    Each one is the requester's plant model (``d.physics``) started at its steady state for one
    gas injection, at the measured pump pressure (``DoeFocus.p_pump_now_bar``, else the middle
    of the focus's band), with the inputs held for one
    experiment's length and no noise: what a network rolled from that state on its own
    predictions must keep saying. The training grid runs every ``step_slpm`` over the DoE's Q_g
    range, its ends included; the validation grid halfway between. The three wells get the same
    injection (they are separate given P_pump). Returns the columns (experiment ids from
    ``first_id``) and ``{"train": ids, "val": ids, ...}``; no columns when the model fails.
    """
    lo, hi = d.q_g_slpm
    n = max(1, math.floor((hi - lo) / step_slpm + 1e-9))
    train_q = lo + step_slpm * np.arange(n + 1)
    if train_q[-1] < hi - 1e-9:
        train_q = np.r_[train_q, hi]
    val_q = 0.5 * (train_q[:-1] + train_q[1:])
    q = np.r_[train_q, val_q]
    # At the measured pump pressure: the plant's Q_l moves about 0.1 L/min per 0.01 bar of it
    # there, so holds at the band's middle (clipped to the design, 1.425 bar for a plant at 1.4)
    # pin the wrong level.
    p_mid = d.focus.p_pump_at_bar
    rows = np.column_stack([q, q, q, np.full_like(q, p_mid)])
    info: dict[str, Any] = {"p_pump_bar": p_mid, "train_q_g_slpm": train_q.tolist(), "val_q_g_slpm": val_q.tolist()}
    try:
        data = doe.simulate_settled(rows, d.v_o, d.experiment_s, dt_s, physics_toml=d.physics)
    except RuntimeError as e:
        return {}, {**info, "skipped": str(e), "train": np.array([], int), "val": np.array([], int)}
    bad = doe.unphysical_experiments(data)
    cols = doe.drop_experiments(data, bad)
    # Row j's hold -> id first_id + j (train ones first, then validation).
    ids = np.unique(cols["experiment"])
    cols["experiment"] = first_id + cols["experiment"]
    info["train"] = first_id + ids[ids < len(train_q)]
    info["val"] = first_id + ids[ids >= len(train_q)]
    info["dropped"] = bad.tolist()
    return cols, info


def steady_reference(d: DoeRequest, wells: list[int], q_step_slpm: float = 0.25, n_p: int = 6) -> list[dict[str, Any]]:
    """The requester's plant model's noise-free steady liquid flow of ``wells`` (1-based) at the
    DoE's opening, on a grid of the gas injection over the DoE's range and of the pump pressure
    over the focus band (``n_p`` points, and the measured pressure): the posterior's
    ``steady_reference`` (docs/CONTRACTS.md). The networks are trained on this model's
    experiments, so it is what their steady state should be; the optimiser centres the members
    on it (``twin_core::SteadyReference``)."""
    lo, hi = d.focus.p_pump_bar
    ps = np.unique(np.r_[np.linspace(lo, hi, n_p), [d.focus.p_pump_at_bar]].round(6))
    q_lo, q_hi = d.q_g_slpm
    qs = np.unique(np.r_[np.arange(q_lo, q_hi, q_step_slpm), [q_hi]].round(6))
    pp, qq = np.meshgrid(ps, qs, indexing="ij")
    rows = np.column_stack([qq.ravel()] * 3 + [pp.ravel()])
    # Each row's first sample is its own steady state.
    data = doe.simulate_settled(rows, d.v_o, 2.0, 1.0, physics_toml=d.physics)
    first = np.unique(data["experiment"], return_index=True)[1]
    out = []
    for w in wells:
        v = np.asarray(data[f"well{w}.q_l_lpm"])[first].reshape(len(ps), len(qs))
        if not np.isfinite(v).all():
            raise ValueError(f"well {w}: the plant model has no steady state over the whole grid")
        out.append(
            {
                "target": f"well{w}.q_l_lpm",
                "p_pump_bar": ps.tolist(),
                "q_g_slpm": qs.tolist(),
                "values": v.tolist(),
                "source": f"plant model of DoE {d.request_id} at v_o {d.v_o[w - 1]:.4f}, noise-free steady states",
            }
        )
    return out


def process_data(p: ProcessData, block_samples: int) -> TrainingData:
    """Inline Meas samples -> columns; a seq gap (or a new run_id) starts a new experiment,
    and each experiment is cut into blocks of ``block_samples`` for the split."""
    if p.samples is None:
        raise ValueError(
            f"data.samples is null: this trainer reads process data inline only (recording {p.recording!r} is not read)"
        )
    if p.to_seq < p.from_seq:
        raise ValueError(f"data.to_seq ({p.to_seq}) is before data.from_seq ({p.from_seq})")
    samples = [(i, m) for i, m in enumerate(p.samples) if p.from_seq <= m.seq <= p.to_seq]
    if len(samples) < 2 * block_samples:
        raise ValueError(
            f"data.samples: {len(samples)} sample(s) in seq {p.from_seq}..={p.to_seq}, need at least "
            f"{2 * block_samples} (two blocks of process.block_samples)"
        )
    wells = sorted(w.well for w in samples[0][1].wells)
    # The sensors only: a virtual plant's ground-truth part, if a sender left it in, is
    # never read (scripts/check_ground_truth.py).
    cols: dict[str, list[float]] = {"t_s": [], "p_pump_bar": []}
    for w in wells:
        for v in WELL_FIELDS:
            cols[f"well{w}.{v}"] = []
    seg = np.zeros(len(samples), dtype=np.int64)
    prev: Meas | None = None
    for j, (i, m) in enumerate(samples):
        by_well = {w.well: w for w in m.wells}
        if sorted(by_well) != wells:
            raise ValueError(f"data.samples[{i}].wells: wells {sorted(by_well)}, the first sample has {wells}")
        if prev is not None:
            seg[j] = seg[j - 1] + (m.run_id != prev.run_id or m.seq != prev.seq + 1)
        prev = m
        cols["t_s"].append(m.t_s)
        cols["p_pump_bar"].append(m.p_pump_bar)
        for w in wells:
            wm = by_well[w]
            for v in WELL_FIELDS:
                cols[f"well{w}.{v}"].append(getattr(wm, v))
    data = {k: np.asarray(v, dtype=np.float64) for k, v in cols.items()}
    # Block index inside each segment, then one id per (segment, block).
    pos = narx.experiment_positions(seg)
    key = seg * (len(seg) + 1) + pos // block_samples
    data["experiment"] = np.cumsum(np.r_[0, key[1:] != key[:-1]]).astype(np.int64)
    n_seg = int(seg[-1]) + 1
    seqs = [m.seq for _, m in samples]
    desc = (
        f"process data run {samples[0][1].run_id!r} seq {min(seqs)}..={max(seqs)}: {len(samples)} samples in "
        f"{n_seg} segment(s), split by {block_samples}-sample blocks"
    )
    detail = {
        "mode": "process_data",
        "from_seq": p.from_seq,
        "to_seq": p.to_seq,
        "samples": len(samples),
        "outside_range": len(p.samples) - len(samples),
        "segments": n_seg,
        "blocks": int(data["experiment"][-1]) + 1,
        "block_samples": block_samples,
        # The inputs' range in this data: a network fine-tuned on process data knows the
        # plant there and nowhere else (a steady stretch identifies a level, not a gain), and
        # the optimiser keeps each retrained well's gas near it (docs/OPTIMIZER.md).
        "input_range": {
            k: [float(np.min(data[k])), float(np.max(data[k]))]
            for k in ["p_pump_bar", *(f"well{w}.q_g_slpm" for w in wells)]
        },
    }
    return TrainingData(data, desc, detail)


def split_train_val(exp: np.ndarray, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Seeded split of the distinct experiment ids into training and validation sets."""
    ids = np.unique(exp)
    if len(ids) < 2:
        raise ValueError(f"need at least 2 experiments (or blocks) to split, got {len(ids)}")
    ids = np.random.default_rng(seed).permutation(ids)
    n_va = min(len(ids) - 1, max(1, round(val_fraction * len(ids))))
    return np.sort(ids[n_va:]), np.sort(ids[:n_va])


# ---------------------------------------------------------------------------------------
# Transfer learning of one network


def _load_flat(model: narx.MisoMLP, theta: np.ndarray) -> None:
    """Set the model's weights in place (the optimizer keeps its references) from posterior order."""
    off = 0
    with torch.no_grad():
        for lin in (m for m in model.net if isinstance(m, torch.nn.Linear)):
            for prm in (lin.weight, lin.bias):
                n = prm.numel()
                prm.copy_(torch.as_tensor(theta[off : off + n], dtype=prm.dtype).view_as(prm))
                off += n
    if off != theta.size:
        raise ValueError(f"parameter vector has {theta.size} entries, the network needs {off}")


@dataclass
class NetResult:
    draws: np.ndarray
    """``[K, P]`` float64 in posterior order."""
    noise_std: float
    info: dict[str, Any]
    times: dict[str, float]


# A draw whose validation MSE exceeds this many times the median draw's is screened out (as
# the pipeline's DRAW_SCREEN_FACTOR).
SCREEN_FACTOR = 10.0
MAX_VERSIONS_KEPT = 16
"""Posterior versions a service keeps for requests' ``init_version`` (about 1 MB each)."""

# Validation rows outside the band that a coverage level must leave for its noise_k to be
# estimated rather than set by the one or two largest residuals.
MIN_EXCEEDANCES = 20


def calibration_level(target: float, noise_k: float, levels: dict[str, float], n_val: int) -> tuple[float, float]:
    """The coverage level at which noise_std is recalibrated, and the band's noise_k there.

    The target level itself when the validation rows can estimate it (at least
    ``MIN_EXCEEDANCES`` outside); else the highest level the parent recorded (provenance
    ``band.levels``, calibrated on the offline validation data) that they can: noise_std is set
    so that that level's noise_k covers its share, and the file's noise_k (the target's)
    then widens it as it did for the parent. A process-data request of 5000 samples has 1000
    validation rows, too few for a 99.9 % level.

    Where the parent recorded no usable level, the level the rows can estimate
    (``1 - MIN_EXCEEDANCES / n_val``), with noise_k scaled by the Gaussian tail ratio: the
    fast answer's one 200-sample validation block cannot estimate a 99.5 % quantile, and a band
    set by its largest residual would not widen when it has less data, nor narrow when it has
    more.
    """
    if n_val * (1 - target) >= MIN_EXCEEDANCES or n_val < 2 * MIN_EXCEEDANCES:
        return target, noise_k
    usable = sorted(
        (float(lv), float(k))
        for lv, k in levels.items()
        if k is not None and n_val * (1 - float(lv)) >= MIN_EXCEEDANCES
    )
    if usable:
        return usable[-1]
    level = 1.0 - MIN_EXCEEDANCES / n_val

    def z(lv: float) -> float:
        return float(scipy.stats.norm.ppf(0.5 * (1.0 + lv)))

    return level, noise_k * z(level) / z(target)


def tolerance_level(level: float, n: int, confidence: float) -> float:
    """The coverage to calibrate at on ``n`` rows so that the band's true coverage is at least
    ``level`` with probability ``confidence``.

    Calibrating to cover ``level`` of the rows themselves leaves the true coverage below it
    about half the time, and by more the fewer rows there are. If the band may leave at most
    ``e`` of the ``n`` rows outside, a band whose true miscoverage is ``1 - level`` would have
    passed with probability ``P(Binomial(n, 1 - level) <= e)``; the largest ``e`` for which
    that is at most ``1 - confidence`` gives the level ``1 - e / n``. For a 0.8 level this is
    0.84 on 190 rows (one 200-sample block) and 0.82 on 760: the allowance shrinks as
    ``1/sqrt(n)``. The rows are taken as independent (one-step residuals nearly are).

    Where no row may be left outside (too few rows for the level and the confidence), the level
    is that band's: every row inside (``1 - 1/(2 n)``, which the calibration's bisection
    reaches only by covering all of them).
    """
    if confidence <= 0 or n <= 0:
        return level
    p = 1.0 - level
    e = int(scipy.stats.binom.ppf(1.0 - confidence, n, p))
    while e >= 0 and scipy.stats.binom.cdf(e, n, p) > 1.0 - confidence:
        e -= 1
    return max(level, 1.0 - max(e, 0.5) / n)


@dataclass
class Finetuned:
    """A network after the one-step fine-tune (:func:`finetune_net`), before :func:`sample_net`."""

    theta: np.ndarray
    """Flat weights ``[1, P]``."""
    k: int
    xy: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]
    info: dict[str, object]
    times: dict[str, float]
    val_experiment: np.ndarray
    """The experiment of each validation row (``xy["val"]``'s rows)."""


class BandRefused(RuntimeError):
    """A network's band is far wider than its calibration data justify (the acceptance check)."""


def typical_error(resid: np.ndarray, experiment: np.ndarray) -> float:
    """The median over experiments of each one's RMS one-step error: what the model typically
    misses by, untouched by the few experiments a coverage level is set by."""
    ids, inv = np.unique(experiment, return_inverse=True)
    rms = np.sqrt(np.bincount(inv, weights=resid**2) / np.bincount(inv))
    return float(np.median(rms)) if len(ids) else float("nan")


def finetune_net(
    spec: narx.NetSpec,
    theta_parent: np.ndarray,
    data: dict[str, np.ndarray],
    train_ids: np.ndarray,
    val_ids: np.ndarray,
    cfg: OnlineConfig,
    seed: int,
) -> Finetuned:
    """Stage 1: fine-tune the parent's mean network on the one-step error."""
    k = theta_parent.shape[0]
    exp = data["experiment"]
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    xy = {}
    val_exp = np.zeros(0)
    for name, ids in (("train", train_ids), ("val", val_ids)):
        x, y, rows = narx.build_xy(data, exp, spec.regressors, spec.target, np.flatnonzero(np.isin(exp, ids)))
        xy[name] = ((x - spec.x_mean) / spec.x_std, (y - spec.y_mean) / spec.y_std, x, y)
        if name == "val":
            val_exp = np.asarray(exp)[rows]
    x_tr, y_tr, _, _ = xy["train"]
    x_va, y_va, _, _ = xy["val"]
    if len(y_tr) < 50 or len(y_va) < 20:
        raise ValueError(
            f"{spec.name}: {len(y_tr)} training and {len(y_va)} validation rows after the lags, need 50 and 20"
        )
    if cfg.finetune.max_train_rows and len(y_tr) > cfg.finetune.max_train_rows:
        sel = np.random.default_rng(seed).choice(len(y_tr), cfg.finetune.max_train_rows, replace=False)
        x_tr, y_tr = x_tr[sel], y_tr[sel]

    # 1. Fine-tune the mean network (the paper's transfer learning), scalers unchanged.
    theta_mean = theta_parent.mean(axis=0)
    f = cfg.finetune
    tr = Trainer(x_tr, y_tr, x_va, y_va, spec.hidden, spec.activation, f.lr, f.batch_size, seed)
    _load_flat(tr.model, theta_mean)
    mse_before = tr.val_loss()
    epochs = max(f.epochs, math.ceil(f.min_steps / math.ceil(len(y_tr) / f.batch_size)))
    res = tr.fit(epochs, f.patience)
    mse_after = tr.val_loss()
    kept_parent = not mse_after < mse_before
    if kept_parent:
        # Training made validation worse (nothing to learn here): sample around the parent.
        _load_flat(tr.model, theta_mean)
        mse_after = mse_before
    theta_ft = tr.model.flat()[0]
    times["finetune"] = time.perf_counter() - t0
    info = {
        "rows_train": len(y_tr),
        "rows_val": len(y_va),
        "epochs": len(res.val_loss),
        "best_epoch": res.best_epoch,
        "kept_parent_mean": kept_parent,
        "val_mse_before": mse_before,
        "val_mse_after": mse_after,
    }
    xy["train"] = (x_tr, y_tr, xy["train"][2], xy["train"][3])
    return Finetuned(theta_ft.numpy().astype(np.float64).reshape(1, -1), k, xy, info, times, val_exp)


def sample_net(
    spec: narx.NetSpec,
    ft: Finetuned,
    band_spec: bandmod.BandSpec,
    target_coverage: float,
    cfg: OnlineConfig,
    seed: int,
    levels: dict[str, float] | None = None,
    pick: Callable[[np.ndarray], np.ndarray] | None = None,
    calibrate_on: np.ndarray | None = None,
) -> NetResult:
    """Stages 2 and 3: K draws around the (refined) fine-tuned weights, noise_std recalibrated.

    ``pick``: given the screened pooled draws ``[N, P]``, the rows of the K members (else K
    evenly spaced ones); the sampler then keeps ``pool_factor`` times more draws per chain.
    ``calibrate_on``: the validation experiments noise_std is calibrated on (all when None or
    when they hold too few rows). Raises :class:`BandRefused` when the acceptance check
    (``band.max_noise_over_typical``) fails."""
    k, times = ft.k, dict(ft.times)
    x_tr, y_tr, _, _ = ft.xy["train"]
    x_va, y_va, x_va_raw, y_va_raw = ft.xy["val"]
    theta_ft = torch.as_tensor(ft.theta[0], dtype=torch.float32)
    with torch.no_grad():
        r = narx.mlp_forward(
            theta_ft.unsqueeze(0), torch.as_tensor(x_tr, dtype=torch.float32), spec.layer_sizes, spec.activation
        )
        r = r[0].numpy() - y_tr
    sigma_s = max(float(np.sqrt(np.mean(r**2))), 1e-6)

    # 2. MCMC around the fine-tuned weights: K draws (pooled over chains, evenly thinned).
    t0 = time.perf_counter()
    keep = math.ceil(k / cfg.mcmc.n_chains)
    if keep > cfg.mcmc.n_samples - cfg.mcmc.burn_in:
        raise ValueError(
            f"mcmc.n_samples - mcmc.burn_in = {cfg.mcmc.n_samples - cfg.mcmc.burn_in} steps cannot give "
            f"{keep} draws per chain (K = {k} over {cfg.mcmc.n_chains} chains)"
        )
    if pick is not None:
        keep = min(keep * cfg.freerun.pool_factor, cfg.mcmc.n_samples - cfg.mcmc.burn_in)
    mc = dataclasses.replace(cfg.mcmc, keep=max(4, keep), seed=seed)
    sizes, act = spec.layer_sizes, spec.activation

    def fwd(theta: torch.Tensor, xb: torch.Tensor) -> torch.Tensor:
        return narx.mlp_forward(theta, xb, sizes, act)

    post = mcmc.GaussianPosterior(
        fwd,
        torch.as_tensor(x_tr, dtype=torch.float32),
        torch.as_tensor(y_tr, dtype=torch.float32),
        sigma=sigma_s,
        prior_std=mc.prior_std,
    )
    # The sampler's step cap comes from a few minibatches' curvature; on small datasets a
    # chain can still hit a sharper batch and diverge after burn-in.  Retry with a tenth of the
    # step (twice), recorded, before giving up on the request.
    retries = 0
    while True:
        try:
            # Predictions on (up to) 200 validation rows get their own R-hat and ESS: whether the
            # chains agree on the band, which the weights' diagnostics cannot say.
            x_check = torch.as_tensor(x_va[:200], dtype=torch.float32)
            mres = mcmc.sample(post, theta_ft, mc, x_check=x_check)
            break
        except FloatingPointError:
            if retries == 2:
                raise
            retries += 1
            mc = dataclasses.replace(mc, step_size=mc.step_size / 10)
    pooled = mres.pooled.astype(np.float64)
    # Runaway draws (a chain that left the data between two divergence checks) are screened
    # out as in the pipeline; K members are then taken evenly from the rest (a kept draw may
    # serve twice when many were screened, which the count in the provenance shows).
    check = np.arange(min(len(y_va), 200))
    with np.errstate(over="ignore", invalid="ignore"):
        err = np.mean((bandmod.ensemble_predict(spec, pooled, x_va_raw[check]) - y_va_raw[check]) ** 2, axis=1)
    finite = np.isfinite(err)
    good = finite & (err <= SCREEN_FACTOR * np.median(err[finite])) if finite.any() else finite
    if not good.any():
        raise RuntimeError(f"{spec.name}: every MCMC draw left the data (validation MSE not finite)")
    screened = int((~good).sum())
    pooled = pooled[good]
    rows = np.round(np.linspace(0, len(pooled) - 1, k)).astype(int) if pick is None else pick(pooled)
    draws = pooled[rows]
    times["mcmc"] = time.perf_counter() - t0

    # 3. noise_std: the smallest that gives the target coverage on validation with the file's
    # noise_k (one for all networks), found as a multiple of the residual noise.
    t0 = time.perf_counter()
    preds = bandmod.ensemble_predict(spec, draws, x_va_raw)
    sigma_phys = sigma_s * spec.y_std
    cal = np.ones(len(y_va_raw), dtype=bool)
    cal_note = f"all {len(np.unique(ft.val_experiment))} validation experiments"
    if calibrate_on is not None:
        sub = np.isin(ft.val_experiment, calibrate_on)
        n_sub = len(np.unique(ft.val_experiment[sub]))
        # Enough rows for the lowest recorded level, or the target itself, to be estimated.
        lowest = min([float(lv) for lv in (levels or {})] + [target_coverage])
        if sub.sum() * (1 - lowest) >= MIN_EXCEEDANCES:
            cal, cal_note = sub, f"the {n_sub} focused validation experiments"
        else:
            cal_note += f" (only {int(sub.sum())} rows in the {n_sub} focused ones)"
    p_cal, y_cal = preds[:, cal], y_va_raw[cal]
    level, level_k = calibration_level(target_coverage, band_spec.noise_k, levels or {}, len(y_cal))
    level_cal = tolerance_level(level, len(y_cal), cfg.band.calibration_confidence)
    if level_k > 0:
        try:
            k_rel = bandmod.calibrate_noise_k([p_cal], [y_cal], [sigma_phys], level_cal, band_spec.kind)
        except RuntimeError as e:
            raise RuntimeError(f"{spec.name}: noise_std calibration: {e}") from e
        noise_std = max(k_rel * sigma_phys / level_k, 1e-3 * sigma_phys)
    else:
        noise_std = sigma_phys
    _, lo, hi = bandmod.band(preds, noise_std, band_spec)
    # The ensemble's own spread (the band without its noise term): the share of the width that
    # is the retraining's uncertainty about the plant rather than the sensors' noise.
    _, lo0, hi0 = bandmod.band(preds, 0.0, band_spec)
    width = float(np.mean(hi[cal] - lo[cal]))
    epistemic_share = float(np.mean(hi0[cal] - lo0[cal])) / width if width > 0 else 0.0
    mean_pred = preds.mean(axis=0)
    typical = typical_error(y_cal - mean_pred[cal], ft.val_experiment[cal])
    ratio = noise_std / typical if typical > 0 else float("inf")
    times["calibrate"] = time.perf_counter() - t0
    limit = cfg.band.max_noise_over_typical
    if limit > 0 and not ratio <= limit:
        ids, inv = np.unique(ft.val_experiment[cal], return_inverse=True)
        rms = np.sqrt(np.bincount(inv, weights=(y_cal - mean_pred[cal]) ** 2) / np.bincount(inv))
        worst = ", ".join(f"{int(ids[i])} ({rms[i]:.3g})" for i in np.argsort(rms)[::-1][:3])
        raise BandRefused(
            f"{spec.name}: band refused, noise_std {noise_std:.3g} is {ratio:.1f} times the typical one-step "
            f"error {typical:.3g} of its calibration data ({cal_note}; band.max_noise_over_typical = {limit:g}): "
            f"a band far wider than the data justify, set by a few experiments (RMS error of the worst: {worst})"
        )
    ys2 = spec.y_std**2
    info = {
        **ft.info,
        "val_mse_before": float(ft.info["val_mse_before"]) * ys2,
        "val_mse_after": float(ft.info["val_mse_after"]) * ys2,
        "val_mse_ensemble_mean": float(np.mean((mean_pred - y_va_raw) ** 2)),
        "val_coverage": bandmod.coverage(y_va_raw, lo, hi),
        "val_coverage_calibrated_on": bandmod.coverage(y_cal, lo[cal], hi[cal]),
        "calibration_level": level,
        "calibration_level_with_allowance": level_cal,
        "calibration_rows": len(y_cal),
        "calibrated_on": cal_note,
        "typical_error": typical,
        "noise_over_typical": ratio,
        "epistemic_share": epistemic_share,
        "coverage_epistemic_only": bandmod.coverage(y_cal, lo0[cal], hi0[cal]),
        "noise_std_parent": spec.noise_std,
        "noise_std": noise_std,
        "mcmc": {
            **{
                kk: mres.diagnostics[kk]
                for kk in ("rhat_max", "ess_bulk_min", "ess_bulk_median", "step_size", "wall_s")
            },
            # Prediction diagnostics on validation rows (arviz); None where arviz gives none (a
            # constant chain): the provenance is JSON, which has no NaN.
            **{
                kk: (v if math.isfinite(v := float(mres.diagnostics.get(kk, math.nan))) else None)
                for kk in ("f_rhat_max", "f_rhat_median", "f_ess_bulk_median")
            },
            "diverged_retries": retries,
            "draws_screened_out": screened,
        },
    }
    return NetResult(draws, noise_std, info, times)


# ---------------------------------------------------------------------------------------
# One request, no bus


@dataclass
class RetrainResult:
    blob: bytes
    version: int
    spec: dict[str, Any]
    wall_s: dict[str, float]


Progress = Callable[[str], None]


def say(msg: str) -> None:
    """One progress line (tqdm-safe), flushed: the scenario runner sends stdout to a log file."""
    tqdm.write(msg, file=sys.stdout)
    sys.stdout.flush()


def _nets_of_wells(nets: list[narx.NetSpec], wells: list[int]) -> list[str]:
    if not wells:
        raise ValueError("wells: empty, nothing to retrain")
    out = []
    for w in dict.fromkeys(wells):
        names = [n.name for n in nets if n.name.startswith(f"well{w}.")]
        if not names:
            have = sorted({n.name.split(".")[0] for n in nets})
            raise ValueError(f"wells: well {w} has no network in the serving posterior (it has {', '.join(have)})")
        out += names
    return out


def _same_net(a: narx.NetSpec, b: narx.NetSpec) -> bool:
    """Whether two networks share architecture, inputs and scalers (their weights fit either):
    their written specs but for the noise level, which each retraining recalibrates."""
    return {**a.to_json(), "noise_std": 0.0} == {**b.to_json(), "noise_std": 0.0}


@dataclasses.dataclass
class _FreeRun:
    """What the free-run stage leaves for the band stage and the provenance."""

    cfg: freerun.FreeRunConfig
    data: dict[str, np.ndarray]
    holds: dict | None
    infos: dict[str, dict[str, object]]


def _free_run_stage(
    req: RetrainRequest,
    cfg: OnlineConfig,
    td: TrainingData,
    split: tuple[np.ndarray, np.ndarray],
    dt_s: float,
    todo: list[str],
    spec_of: dict[str, narx.NetSpec],
    tuned: dict[str, Finetuned],
    wall: dict[str, float],
    log: Progress,
    tag: str,
) -> _FreeRun:
    """The free-run refinement of the fine-tuned networks, one well at a time (its networks
    feed each other's lags), on the focused experiments and the hold experiments where the
    config asks for them; updates ``tuned`` in place."""
    train_ids, val_ids = split
    focus = req.data.doe.focus if isinstance(req.data, OfflineDoe) else None
    doe_req = req.data.doe if isinstance(req.data, OfflineDoe) else None
    freeruns: dict[str, dict[str, object]] = {}
    fr_cfg = cfg.freerun
    if req.init_version is not None:
        fr_cfg = dataclasses.replace(fr_cfg, iters=fr_cfg.iters_settled)
    fr_train, fr_val, fr_on = train_ids, val_ids, "all experiments"
    if fr_cfg.enabled and fr_cfg.focus_only and focus is not None and focus.share > 0:
        near = freerun.focus_experiments(td.columns, focus.p_pump_bar)
        ft, fv = np.intersect1d(train_ids, near), np.intersect1d(val_ids, near)
        if len(ft) >= fr_cfg.min_focus_experiments and len(fv) >= 1:
            fr_train, fr_val = ft, fv
            fr_on = f"the {len(ft)}/{len(fv)} focused experiments"
        else:
            fr_on = f"all experiments (only {len(ft)}/{len(fv)} focused)"
    fr_data, holds = td.columns, None
    if fr_cfg.enabled and fr_cfg.holds and focus is not None and focus.share > 0 and doe_req.v_o_end is None:
        t0 = time.perf_counter()
        cols, holds = hold_data(doe_req, dt_s, fr_cfg.hold_step_slpm, int(td.columns["experiment"].max()) + 1)
        if cols:
            fr_data = {k: np.concatenate([v, cols[k]]) for k, v in td.columns.items() if k in cols}
            fr_train, fr_val = np.r_[fr_train, holds["train"]], np.r_[fr_val, holds["val"]]
            fr_on += f" and {len(holds['train'])}/{len(holds['val'])} hold experiments"
        else:
            fr_on += f" (no hold experiments: {holds['skipped']})"
        wall["holds"] = time.perf_counter() - t0
    if fr_cfg.enabled:
        wells = dict.fromkeys(spec_of[n].target.split(".")[0] for n in todo)
        for well in wells:
            group = [n for n in todo if spec_of[n].target.startswith(f"{well}.")]
            t0 = time.perf_counter()
            fr = freerun.refine(
                [spec_of[n] for n in group],
                {n: tuned[n].theta for n in group},
                fr_data,
                fr_train,
                fr_val,
                fr_cfg,
                cfg.seed + 7,
                None if holds is None else np.r_[holds["train"], holds["val"]],
            )
            fr.info["on"] = fr_on
            if holds is not None:
                fr.info["holds"] = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in holds.items()}
            for n in group:
                tuned[n].theta = fr.thetas[n]
                tuned[n].times["freerun"] = (time.perf_counter() - t0) / len(group)
            freeruns[well] = fr.info
            inf = fr.info
            if "skipped" in inf:
                log(f"{tag} {well}: free run skipped: {inf['skipped']}")
            else:
                log(
                    f"{tag} {well}: free run on {fr_on}, {inf['steps']} steps, validation simulation MSE (scaled) "
                    f"{inf['val_sim_mse_before']:.3g} -> {inf['val_sim_mse_after']:.3g}"
                    f"{'' if fr.kept else ' (not kept)'} ({inf['wall_s']:.1f} s)"
                )
    return _FreeRun(fr_cfg, fr_data, holds, freeruns)


def handle_request(
    req: RetrainRequest,
    parent_bytes: bytes,
    cfg: OnlineConfig,
    progress: Progress | None = None,
    init_bytes: bytes | None = None,
) -> RetrainResult:
    """Build the new posterior for ``req`` from the serving one (``parent_bytes``).

    ``init_bytes``: the posterior of ``req.init_version``, whose networks of the retrained wells
    the fine-tune starts from instead of the serving ones (a retraining at a settled state after
    one along a degradation: the serving networks are a blend of the openings the degradation
    spanned, whose bias a fine-tune from them keeps). The rest of the posterior is the serving
    one's. ``None`` where that version is not at hand: the serving networks, and it says so.
    """
    log = progress or say
    tag = f"[retrain {req.request_id}]"
    torch.set_num_threads(cfg.torch_threads)
    t_all = time.perf_counter()
    wall: dict[str, float] = {}

    t0 = time.perf_counter()
    try:
        parent = export.read(parent_bytes)
    except (ValueError, KeyError, json.JSONDecodeError) as e:
        raise ValueError(f"serving posterior: {e}") from e
    raw = st_load(parent_bytes)
    header_len = int.from_bytes(parent_bytes[:8], "little")
    meta = json.loads(parent_bytes[8 : 8 + header_len]).get("__metadata__", {})
    k = parent.k
    parent_version = int(parent.spec["version"])
    todo = _nets_of_wells(parent.nets, req.wells)
    band_spec = bandmod.BandSpec(**{kk: parent.spec["band"][kk] for kk in ("kind", "lower_q", "upper_q", "noise_k")})
    prov_parent = parent.spec.get("provenance") or {}
    target = cfg.band.target_coverage or float(
        (prov_parent.get("band") or {}).get("target_coverage", BandConfig().target_coverage)
    )
    # The parent's band levels carry over only while its noise_k is the one they were
    # calibrated with (a target set in this service's config starts from the file's).
    levels = (prov_parent.get("band") or {}).get("levels") or {} if not cfg.band.target_coverage else {}
    wall["load"] = time.perf_counter() - t0
    log(f"{tag} load: posterior v{parent_version}, K = {k}, retraining {', '.join(todo)} ({wall['load']:.1f} s)")

    t0 = time.perf_counter()
    dt_s = float(parent.spec.get("dt_s", 1.0))
    if isinstance(req.data, OfflineDoe):
        td = doe_data(req.data.doe, dt_s)
    else:
        td = process_data(req.data, cfg.process.block_samples)
    train_ids, val_ids = split_train_val(td.columns["experiment"], cfg.finetune.val_fraction, cfg.seed)
    wall["data"] = time.perf_counter() - t0
    log(
        f"{tag} data: {td.description}; {len(td.columns['experiment'])} rows, "
        f"{len(train_ids)}/{len(val_ids)} train/val experiments ({wall['data']:.1f} s)"
    )

    names = [n.name for n in parent.nets]
    spec_of = {n.name: n for n in parent.nets}
    start = {name: parent.thetas[names.index(name)] for name in todo}
    init_used: int | None = None
    if req.init_version is not None:
        if init_bytes is None:
            log(
                f"{tag} init: posterior v{req.init_version} is not at hand; starting from the serving v{parent_version}"
            )
        else:
            init = export.read(init_bytes)
            init_of = {n.name: (n, init.thetas[i]) for i, n in enumerate(init.nets)}
            same = [n for n in todo if n in init_of and _same_net(init_of[n][0], spec_of[n])]
            for n in same:
                start[n] = init_of[n][1]
            init_used = int(init.spec["version"]) if same else None
            other = [n for n in todo if n not in same]
            log(
                f"{tag} init: {', '.join(same) or 'no network'} from posterior v{init.spec['version']}"
                + (f"; {', '.join(other)} from the serving v{parent_version} (not the same network)" if other else "")
            )
    tuned: dict[str, Finetuned] = {}
    for j, name in enumerate(todo):
        i = names.index(name)
        tuned[name] = finetune_net(
            parent.nets[i], start[name], td.columns, train_ids, val_ids, cfg, cfg.seed + 1000 * j + 1
        )
    focus = req.data.doe.focus if isinstance(req.data, OfflineDoe) else None
    doe_req = req.data.doe if isinstance(req.data, OfflineDoe) else None
    fr = _free_run_stage(req, cfg, td, (train_ids, val_ids), dt_s, todo, spec_of, tuned, wall, log, tag)
    fr_cfg, fr_data, holds, freeruns = fr.cfg, fr.data, fr.holds, fr.infos
    cal_exps = None
    if cfg.band.calibrate_on_focus and focus is not None and focus.share > 0:
        cal_exps = freerun.focus_experiments(td.columns, focus.p_pump_bar)
    results: dict[str, NetResult] = {}
    for j, name in enumerate(todo):
        well = spec_of[name].target.split(".")[0]
        pick = None
        if holds is not None and fr_cfg.select_members and len(holds["train"]) + len(holds["val"]):
            group = [spec_of[n] for n in todo if spec_of[n].target.startswith(f"{well}.")]
            pick = freerun.member_picker(
                group, {n.name: tuned[n.name].theta for n in group}, name, fr_data, holds, parent.k
            )
        r = sample_net(
            spec_of[name], tuned[name], band_spec, target, cfg, cfg.seed + 1000 * j + 1, levels, pick, cal_exps
        )
        if pick is not None:
            r.info["member_selection"] = pick.info
        results[name] = r
        for st, s in r.times.items():
            wall[st] = wall.get(st, 0.0) + s
        inf = r.info
        log(
            f"{tag} {name}: fine-tune {inf['epochs']} epochs, val MSE {inf['val_mse_before']:.3g} -> "
            f"{inf['val_mse_after']:.3g} ({r.times['finetune']:.1f} s); mcmc {mcmc_label(cfg)}, "
            f"R-hat max {inf['mcmc']['rhat_max']:.2f}, "
            f"prediction R-hat median {inf['mcmc']['f_rhat_median'] or math.nan:.2f} "
            f"({r.times['mcmc']:.1f} s); noise_std {inf['noise_std_parent']:.3g} -> {r.noise_std:.3g}, "
            f"val coverage {inf['val_coverage']:.3f}, epistemic share {inf['epistemic_share']:.1%} "
            f"({inf['rows_train']} training rows)"
        )

    t0 = time.perf_counter()
    version = max(parent_version, req.posterior_version) + 1
    tensors = dict(raw)
    dtype = next(iter(raw.values())).dtype
    spec = copy.deepcopy(parent.spec)
    for nd in spec["networks"]:
        if nd["name"] not in results:
            continue
        ns = parent.nets[[n.name for n in parent.nets].index(nd["name"])]
        parts = narx.unflatten(torch.as_tensor(results[nd["name"]].draws), ns.layer_sizes)
        for pname, _ in narx.param_shapes(ns.layer_sizes):
            key = f"{ns.name}.{pname}"
            tensors[key] = np.ascontiguousarray(parts[pname].numpy().astype(dtype).reshape(raw[key].shape))
        nd["noise_std"] = results[nd["name"]].noise_std
    spec["version"] = version
    # The unchanged wells keep the parent's reference; a retrained one gets its own, at a
    # focused DoE's one opening (along a degradation or from process data there is none).
    retrained_wells = sorted({int(spec_of[n].target.split(".")[0][4:]) for n in todo})
    refs = [
        r
        for r in parent.spec.get("steady_reference") or []
        if int(r["target"].split(".")[0][4:]) not in retrained_wells
    ]
    ref_note = "none"
    if cfg.steady_reference and doe_req is not None and doe_req.v_o_end is None and focus is not None:
        t1 = time.perf_counter()
        try:
            refs += steady_reference(doe_req, retrained_wells)
            ref_note = f"wells {retrained_wells} at {doe_req.v_o}"
        except (RuntimeError, ValueError) as e:
            ref_note = f"none: {e}"
        wall["steady_reference"] = time.perf_counter() - t1
    spec.pop("steady_reference", None)
    if refs:
        spec["steady_reference"] = sorted(refs, key=lambda r: r["target"])
    log(f"{tag} steady reference: {ref_note}")
    wall["assemble"] = time.perf_counter() - t0
    spec["provenance"] = {
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "parent_version": parent_version,
        "init_version": init_used,
        "retrain_request_id": req.request_id,
        "run_id": req.run_id,
        "request_seq": req.seq,
        "request_t_s": req.t_s,
        "wells": list(dict.fromkeys(req.wells)),
        "data": td.description,
        "data_detail": td.detail,
        "sampler": (
            f"{mcmc_label(cfg)} from the fine-tuned mean of v{parent_version}; K = {k} "
            f"(pooled, evenly thinned); fine-tune Adam lr {cfg.finetune.lr}, <= {cfg.finetune.epochs} epochs"
        ),
        "seed": cfg.seed,
        "config": cfg.name,
        "retrained": {n: r.info for n, r in results.items()},
        "free_run": freeruns,
        "unchanged": [n.name for n in parent.nets if n.name not in results],
        "band": {"noise_k": band_spec.noise_k, "target_coverage": target, "levels": levels},
        "wall_s": wall,
        "parent": {kk: prov_parent.get(kk) for kk in ("created_utc", "data", "retrain_request_id")},
    }
    wall["total_before_push"] = time.perf_counter() - t_all
    meta = {**meta, "spec": json.dumps(spec)}
    blob = st_save(tensors, metadata=meta)
    try:
        from . import _native

        _native.Posterior.from_bytes(blob)
    except ImportError:
        pass
    except Exception as e:
        raise RuntimeError(f"the new posterior does not load in twin_core: {e}") from e
    log(f"{tag} assemble: v{version}, {len(blob) / 1e6:.1f} MB ({time.perf_counter() - t0:.1f} s)")
    return RetrainResult(blob, version, spec, wall)


def mcmc_label(cfg: OnlineConfig) -> str:
    m = cfg.mcmc
    return f"{m.sampler} {m.n_chains} chains x {m.n_samples} steps ({m.burn_in} burn-in)"


# ---------------------------------------------------------------------------------------
# The service


@dataclass
class _Job:
    request: RetrainRequest | None
    request_id: str | None
    error: str | None = None
    """A request that failed before it was handled (undecodable, superseded)."""
    superseded: bool = False


class _Heartbeat:
    """Says, every ``interval_s`` while a request trains, that this trainer is at work on it:
    ``progress`` with the stage last logged and the work done (``progress.steps()``). A thread of
    its own, so that a long stage still beats; the count it sends grows only while the training
    loops run, so a trainer that hangs is told from one that is slow."""

    def __init__(self, publish: Callable[..., None], request_id: str, interval_s: float) -> None:
        self._publish, self.request_id, self.interval_s = publish, request_id, interval_s
        self.stage = "accepted"
        self._t0 = time.perf_counter()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="trainer-heartbeat", daemon=True)

    def __enter__(self) -> _Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                self._publish(
                    "progress",
                    self.request_id,
                    detail=self.stage,
                    wall_s=time.perf_counter() - self._t0,
                    steps=progress.steps(),
                )
            except Exception as e:  # a closed session at shutdown: the training decides
                say(f"[serve] heartbeat for {self.request_id}: {e}")
                return


class Service:
    """One zenoh session: subscribers queue requests and posteriors, ``run`` trains and pushes."""

    def __init__(
        self,
        connect: str,
        site: str,
        model: str | Path,
        cfg: OnlineConfig,
        once: bool = False,
        workdir: str | Path | None = None,
        progress: Progress | None = None,
        signing_key: str | Path | None = None,
        zenoh_config: str | Path | None = None,
        trusted_keys: list[str | Path] | None = None,
        unsigned_model: bool = False,
    ) -> None:
        from . import signing

        self.connect, self.site, self.cfg, self.once = connect, site, cfg, once
        # The twin takes only signed posteriors: a missing key fails here, naming the file,
        # rather than after the first training.
        self.signing_key = signing.load_key(signing_key or signing.DEFAULT_SIGNING_KEY)
        # Whose posteriors this trainer builds on: its own (what the twin announces after a
        # push) and the keys named. A parent that does not verify is refused, so a forged
        # announcement is never laundered into a posterior signed by this trainer's key.
        self.trusted = [signing.public_key(self.signing_key), *signing.load_public_keys(list(trusted_keys or []))]
        self.zenoh_config = None if zenoh_config is None else Path(zenoh_config)
        self.workdir = None if workdir is None else Path(workdir)
        self.say = progress or say
        p = Path(model)
        if not p.is_file():
            raise FileNotFoundError(f"--model {p}: no such file")
        if unsigned_model:
            self._current = p.read_bytes()
            self._current_src = f"{p} (UNSIGNED: --unsigned-model)"
        else:
            try:
                self._current = signing.verify_file(p, self.trusted)
            except ValueError as e:
                raise ValueError(
                    f"--model {p} is not signed by a trusted key: {e}; sign it (`secure init` signs the shipped "
                    "models; `python -m offline_train sign FILE`), name its key with --trusted-key, or pass "
                    "--unsigned-model"
                ) from None
            self._current_src = str(p)
        # Every posterior version this service has held, for a request's init_version.
        self._versions: dict[int, bytes] = {}
        self._remember(self._current, export.read(self._current).spec)  # fail at start, not at the first request
        self.trainer_id = f"trainer-{os.getpid()}"
        self._cv = threading.Condition()
        self._queue: list[_Job] = []
        self._stop = threading.Event()
        self.last_status: TrainerStatus | None = None
        # Announcements refused (the reason each), for the service loop to report.
        self._refused: list[str] = []
        # The heartbeat thread and the service loop both publish.
        self._pub_lock = threading.Lock()

    def _remember(self, blob: bytes, spec: dict[str, Any]) -> None:
        v = int(spec.get("version", 0))
        self._versions[v] = blob
        while len(self._versions) > MAX_VERSIONS_KEPT:
            del self._versions[min(self._versions)]

    def stop(self) -> None:
        self._stop.set()
        with self._cv:
            self._cv.notify_all()

    def key(self, rel: str) -> str:
        return f"gaslift/{self.site}/{rel}"

    # Callbacks (zenoh's threads): decode and queue, nothing slow.
    def _on_retrain(self, sample: Any) -> None:
        payload = sample.payload.to_bytes()
        try:
            req = RetrainRequest.from_bytes(payload)
        except MessageError as e:
            job = _Job(None, request_id_of(payload), f"malformed retrain request: {e}")
            with self._cv:
                self._queue.append(job)
                self._cv.notify_all()
            return
        with self._cv:
            wells = sorted(set(req.wells))
            for old in self._queue:
                if old.request is not None and old.error is None and sorted(set(old.request.wells)) == wells:
                    old.error = f"superseded by request {req.request_id} for the same wells {wells}"
                    old.superseded = True
            self._queue.append(_Job(req, req.request_id))
            self._cv.notify_all()

    def _on_posterior(self, sample: Any) -> None:
        from . import signing

        data = sample.payload.to_bytes()
        att = sample.attachment
        try:
            signing.verify(data, None if att is None else att.to_bytes(), self.trusted)
        except ValueError as e:
            reason = (
                f"refused the posterior announced on {self.key('twin/posterior')}: {e}; keeping {self._current_src}"
            )
            self.say(f"[serve] {reason}")
            with self._cv:
                self._refused.append(reason)
                self._cv.notify_all()
            return
        try:
            spec = export.read(data).spec
            v = spec["version"]
        except Exception as e:  # a bad announcement must not replace a good posterior
            self.say(f"[serve] ignoring an unreadable posterior on {self.key('twin/posterior')}: {e}")
            return
        with self._cv:
            self._current, self._current_src = data, f"twin/posterior v{v}"
            self._remember(data, spec)
        self.say(f"[serve] current posterior: v{v} from the twin")

    def _publish(self, pub: Any, state: str, request_id: str | None = None, **kw: Any) -> None:
        st = TrainerStatus(self.trainer_id, state, request_id, **kw)
        with self._pub_lock:
            self.last_status = st
            pub.put(st.to_bytes())

    def _stage_log(self, beat: _Heartbeat) -> Progress:
        """The log a request's stages write to: each line is a stage done (one step of work, and
        the stage the heartbeat names), then ``stage_delay_s`` of slow work where a test asks."""
        delay = self.cfg.service.stage_delay_s

        def log(msg: str) -> None:
            self.say(msg)
            beat.stage = msg[:200]
            progress.tick()
            end = time.monotonic() + delay
            while time.monotonic() < end:
                time.sleep(min(0.25, end - time.monotonic()))
                progress.tick()

        return log

    def run(self) -> int:
        """Serve until stopped (SIGTERM, Ctrl-C, ``stop()``) or, with ``once``, one request.

        Returns 0, or with ``once`` 1 when that request failed."""
        import zenoh

        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, _raise_interrupt)
        rc = 0
        try:
            try:
                if self.zenoh_config is not None:
                    conf = zenoh.Config.from_file(str(self.zenoh_config))
                else:
                    conf = bus._session_config(self.connect)
                session_cm = zenoh.open(conf)
            except Exception as e:  # zenoh.ZError: no endpoint, bad config
                where = self.zenoh_config or self.connect
                raise RuntimeError(f"zenoh session to {where}: {e}") from e
            with session_cm as session:
                pub = session.declare_publisher(self.key("trainer/status"))
                subs = [
                    session.declare_subscriber(self.key("twin/retrain"), self._on_retrain),
                    session.declare_subscriber(self.key("twin/posterior"), self._on_posterior),
                ]
                self.say(
                    f"[serve] {self.trainer_id} on {self.connect}, site {self.site}: listening on "
                    f"{self.key('twin/retrain')}; posterior from {self._current_src}; config {self.cfg.name}"
                )
                last_ready = -math.inf
                while not self._stop.is_set():
                    with self._cv:
                        if not self._queue and not self._refused:
                            wait = self.cfg.service.status_interval_s - (time.monotonic() - last_ready)
                            if wait > 0:
                                self._cv.wait(timeout=wait)
                        job = self._queue.pop(0) if self._queue else None
                        refused, self._refused = self._refused, []
                    if self._stop.is_set():
                        break
                    for reason in refused:
                        self._publish(pub, "failed", None, detail=reason)
                    if job is None:
                        self._publish(pub, "ready", detail=f"posterior {self._current_src}")
                        last_ready = time.monotonic()
                        continue
                    ok = self._handle(session, pub, job)
                    last_ready = -math.inf
                    # A superseded request does not end --once: the newer one is queued.
                    if self.once and not job.superseded:
                        rc = 0 if ok else 1
                        break
                for s in subs:
                    s.undeclare()
        except KeyboardInterrupt:
            self.say("[serve] interrupted, shutting down")
        return rc

    def _handle(self, session: Any, pub: Any, job: _Job) -> bool:
        if job.error is not None or job.request is None:
            self.say(f"[serve] failed {job.request_id}: {job.error}")
            self._publish(pub, "failed", job.request_id, detail=job.error or "")
            return False
        req = job.request
        t0 = time.perf_counter()
        mode = req.data.mode
        self._publish(pub, "accepted", req.request_id, detail=f"wells {req.wells} from {mode}")
        beat = _Heartbeat(
            lambda *a, **kw: self._publish(pub, *a, **kw), req.request_id, self.cfg.service.status_interval_s
        )
        try:
            with self._cv:
                parent = self._current
                init = None if req.init_version is None else self._versions.get(req.init_version)
            with beat:
                res = handle_request(req, parent, self.cfg, self._stage_log(beat), init)
            if self.workdir is not None:
                self.workdir.mkdir(parents=True, exist_ok=True)
                stem = f"posterior_v{res.version}"
                export.write(self.workdir / f"{stem}.safetensors", res.blob)
                (self.workdir / f"{stem}.json").write_text(json.dumps(res.spec["provenance"], indent=2))
            tp = time.perf_counter()
            version = bus.push_posterior(
                res.blob,
                self.connect,
                self.site,
                timeout_s=self.cfg.service.push_timeout_s,
                session=session,
                signing_key=self.signing_key,
            )
            with self._cv:
                self._current, self._current_src = res.blob, f"pushed v{version}"
                self._remember(res.blob, res.spec)
            wall = time.perf_counter() - t0
            self.say(
                f"[retrain {req.request_id}] push: accepted as v{version} ({time.perf_counter() - tp:.1f} s); "
                f"request to push {wall:.1f} s"
            )
            self._publish(pub, "pushed", req.request_id, detail=f"wells {req.wells}", version=version, wall_s=wall)
            return True
        except KeyboardInterrupt:
            self._publish(pub, "failed", req.request_id, detail="the trainer is shutting down")
            raise
        except Exception as e:  # any failure is reported, and the service keeps serving
            wall = time.perf_counter() - t0
            reason = f"{type(e).__name__}: {e}"
            self.say(f"[retrain {req.request_id}] failed after {wall:.1f} s: {reason}")
            self._publish(pub, "failed", req.request_id, detail=reason, wall_s=wall)
            return False


def _raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def serve(
    connect: str = "tcp/127.0.0.1:7447",
    site: str = "lab",
    model: str | Path = "models/default.safetensors",
    config: str | Path = "online",
    once: bool = False,
    workdir: str | Path | None = None,
    signing_key: str | Path | None = None,
    zenoh_config: str | Path | None = None,
    stage_delay_s: float | None = None,
    trusted_keys: list[str | Path] | None = None,
    unsigned_model: bool = False,
) -> int:
    cfg = load_config(config)
    if stage_delay_s is not None:
        cfg.service.stage_delay_s = stage_delay_s
        cfg.validate(f"--stage-delay-s {stage_delay_s}")
    return Service(
        connect,
        site,
        model,
        cfg,
        once=once,
        workdir=workdir,
        signing_key=signing_key,
        zenoh_config=zenoh_config,
        trusted_keys=trusted_keys,
        unsigned_model=unsigned_model,
    ).run()
