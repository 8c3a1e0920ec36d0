"""Type stubs of the Rust extension (src/lib.rs)."""

from os import PathLike

import numpy as np
import numpy.typing as npt

class NativeError(Exception):
    """An error reported by the Rust side (plant simulation or posterior)."""

class PushRejected(NativeError):
    """The twin refused a posterior push; the message is its reason."""

def push_posterior(
    path_or_bytes: bytes | str | PathLike[str],
    connect: str = "tcp/127.0.0.1:7447",
    site: str = "lab",
    timeout_s: float = 10.0,
    signature: bytes | None = None,
) -> int:
    """Push a posterior to the twin's ``twin/posterior`` queryable; the version now serving.

    Raises ``PushRejected`` (the twin's reason), ``TimeoutError`` (no twin answered),
    ``ConnectionError`` (nothing listens at ``connect``) or ``NativeError``.
    """

def simulate_batch(
    q_g_slpm: npt.NDArray[np.float64],
    p_pump_bar: npt.NDArray[np.float64],
    v_o: npt.NDArray[np.float64],
    n_samples: int,
    dt_s: float = 1.0,
    noise: bool = False,
    seed: int = 0,
    start_q_g_slpm: tuple[float, float, float] | None = None,
    start_p_pump_bar: float | None = None,
    substeps: int = 1,
    newton_max_iter: int = 10,
    max_halvings: int = 6,
    threads: int | None = None,
    physics_toml: str | None = None,
) -> dict[str, npt.NDArray[np.float64]]:
    """N experiments x n_samples rows; columns ``experiment`` and the CONTRACTS.md names."""

def simulate_inputs(
    q_g_slpm: npt.NDArray[np.float64],
    p_pump_bar: npt.NDArray[np.float64],
    v_o: npt.NDArray[np.float64],
    dt_s: float = 1.0,
    physics_toml: str | None = None,
) -> dict[str, npt.NDArray[np.float64]]:
    """One noise-free run on recorded inputs from the steady state of row 0:
    ``well{i}.q_l_lpm`` and ``well{i}.p_rh_bar`` (bar a) per row."""

def normalize_physics(text: str) -> str:
    """A physics file parsed and validated by plant_sim, every field written out."""

def allocate_field(problem_json: str) -> str:
    """field_alloc's decision (JSON) for a field problem (JSON): allocation, ranked moves,
    active limits and their shadow prices."""

def synthetic_field(
    wells: int,
    plants: int,
    seed: int,
    compressor_share: float = 0.0,
    shut_in_share: float = 0.0,
) -> str:
    """A seeded synthetic field problem (JSON) with curves of the rig's size and shape."""

class Posterior:
    @staticmethod
    def from_file(path: str | PathLike[str]) -> Posterior: ...
    @staticmethod
    def from_bytes(data: bytes) -> Posterior: ...
    @property
    def k(self) -> int: ...
    @property
    def file_dtype(self) -> str: ...
    @property
    def spec_json(self) -> str: ...
    @property
    def net_names(self) -> list[str]: ...
    def predict_batch(self, net: str, rows: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """Predictions ``[n, K]`` in physical units on raw regressors ``rows [n, n_0]``."""
