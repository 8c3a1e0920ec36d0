"""The real rig's records (``../shared/data/rig``, CC BY 4.0: Matias et al., J. Process Control
115 (2022), repository Process-Optimization-and-Control/ProductionOptRig) as tables a data
source reads: ``import-rig FILE.mat --out FILE.parquet`` writes the 1 s table (a time column and
one column per instrument tag) and its tag map ``FILE.tags.toml`` beside it (docs/DATA_SOURCE.md).

The applied reservoir-valve openings (``dist``, where the file has them) become the columns
``dist_well1..3`` and the tag map's ``[truth]`` table: ground truth of the disturbance, for
scoring only; a data source never publishes them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

# The rows of DATA{1} (README_DATA.txt), as historian tag names. ``.SP`` is a setpoint, ``.I``
# a valve or pump current.
RIG_COLUMNS = [
    "time_s",
    "FIC-104.SP",
    "FIC-104",
    "FIC-105.SP",
    "FIC-105",
    "FIC-106.SP",
    "FIC-106",
    "CV-101.SP",
    "FI-101",
    "CV-102.SP",
    "FI-102",
    "CV-103.SP",
    "FI-103",
    "dP-101",
    "dP-102",
    "dP-103",
    "CV-107.SP",
    "PI-101",
    "CV-108.SP",
    "PI-102",
    "CV-109.SP",
    "PI-103",
    "PI-104.SP",
    "PI-104",
    "TI-101",
    "TI-102",
    "TI-103",
    "CV-101.I",
    "CV-102.I",
    "CV-103.I",
    "CV-107.I",
    "CV-108.I",
    "CV-109.I",
    "PUMP.I",
]

# Signal -> (column, unit) for the tag map: the instruments README_DATA.txt names.
RIG_SIGNALS = {
    "p_pump_bar": ("PI-104", "bar_g"),
    **{f"well{i}.q_g_slpm": (f"FIC-10{3 + i}", "sl_min") for i in (1, 2, 3)},
    **{f"well{i}.q_l_lpm": (f"FI-10{i}", "l_min") for i in (1, 2, 3)},
    **{f"well{i}.p_rh_bar": (f"PI-10{i}", "mbar_g") for i in (1, 2, 3)},
}


def load_rig_mat(path: Path) -> dict[str, np.ndarray]:
    """The 1 s table of one record as named columns (``dist_well<i>`` where present)."""
    import scipy.io as sio
    from scipy.io.matlab import MatReadError

    try:
        d = sio.loadmat(str(path))
    except (OSError, ValueError, MatReadError) as e:
        raise ValueError(f"{path}: not a readable MATLAB file ({e})") from e
    if "DATA" not in d:
        raise ValueError(f"{path}: no DATA variable (expected the rig's DATA{{1}}.B table)")
    try:
        table = np.asarray(d["DATA"][0, 0]["B"][0, 0], dtype=np.float64)
    except (IndexError, KeyError, ValueError) as e:
        raise ValueError(f"{path}: DATA{{1}} has no 34 x N field B ({e})") from e
    if table.ndim != 2 or table.shape[0] != len(RIG_COLUMNS):
        raise ValueError(f"{path}: DATA{{1}}.B is {table.shape}, expected {len(RIG_COLUMNS)} rows")
    cols = {name: table[i] for i, name in enumerate(RIG_COLUMNS)}
    if "dist" in d:
        dist = np.asarray(d["dist"], dtype=np.float64)
        if dist.shape != (3, table.shape[1]):
            raise ValueError(f"{path}: dist is {dist.shape}, expected (3, {table.shape[1]})")
        for i in range(3):
            cols[f"dist_well{i + 1}"] = dist[i]
    if "profit" in d:
        profit = np.asarray(d["profit"], dtype=np.float64).ravel()
        if profit.size == table.shape[1]:
            cols["profit"] = profit
    return cols


def tag_map_text(source: str, has_dist: bool) -> str:
    """The tag map of a converted record (TOML)."""
    lines = [
        f"# Tag map of {source}, converted by `python -m offline_train import-rig`.",
        "# Data: NTNU three-well gas-lift rig, Matias et al., J. Process Control 115 (2022),",
        "# github.com/Process-Optimization-and-Control/ProductionOptRig; licence CC BY 4.0.",
        "# Format: docs/DATA_SOURCE.md.",
        "schema_version = 1",
        "",
        "[table]",
        'time_column = "time_s"',
        'time_unit = "s"',
        "dt_s = 1.0",
        "# Gauge readings convert with 1.01325 bar (PLANT_MODEL.md).",
        "p_atm_bar = 1.01325",
        "# The riser pressures are logged in whole mbar and repeat for up to about 11 s at",
        "# steady state: 30 samples unchanged is a stuck transmitter, not quantisation.",
        "frozen_samples = 30",
        "",
        "[signals]",
    ]
    for name, (col, unit) in RIG_SIGNALS.items():
        lines.append(f'"{name}" = {{ column = "{col}", unit = "{unit}" }}')
    if has_dist:
        lines += [
            "",
            "# The applied reservoir-valve openings: ground truth, for scoring only.",
            "[truth]",
        ]
        lines += [f'"well{i}.v_o" = {{ column = "dist_well{i}", unit = "fraction" }}' for i in (1, 2, 3)]
    return "\n".join(lines) + "\n"


def import_rig(path: Path, out: Path) -> tuple[Path, Path]:
    """Convert one record; returns (table, tag map). ``out`` ends in .parquet or .csv."""
    cols = load_rig_mat(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix == ".parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        pq.write_table(pa.table(cols), out, compression="snappy")
    elif out.suffix == ".csv":
        names = list(cols)
        data = np.column_stack([cols[n] for n in names])
        np.savetxt(out, data, delimiter=",", header=",".join(names), comments="", fmt="%.10g")
    else:
        raise ValueError(f"--out {out}: expected a .parquet or .csv file")
    tags = out.with_suffix(".tags.toml")
    tags.write_text(tag_map_text(path.name, "dist_well1" in cols))
    return out, tags
