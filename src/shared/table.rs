//! Recorded plant data: a table (CSV or Parquet: a time column plus one column per tag, as a
//! historian exports it) and a tag map (TOML) that says which column is which signal of
//! `plant/meas`, in which unit. [`Record::load`] turns the two into the samples a data source
//! publishes, in the bus's units, with every data-quality problem counted and flagged:
//!
//! - a missing value (empty cell, `NaN`, a Parquet null) or an out-of-range one is replaced by
//!   the tag's last good value and flagged `missing` / `out_of_range` (the twin predicts the
//!   sample but does not score that reading);
//! - a value repeated for more than `frozen_samples` samples is flagged `frozen` (published
//!   as read: a quantised sensor repeats itself honestly for a while);
//! - a time step over 1.5 sampling intervals flags a `gap` on `t_s`; rows without a time, with
//!   a repeated time or going back in time are dropped and counted;
//! - rows before every signal has had one good value are dropped and counted.
//!
//! A malformed file (unreadable, a cell that is not a number, a column the tag map names but
//! the table lacks) is an error naming the file, the row and the column. The format is
//! documented in docs/DATA_SOURCE.md.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail, ensure};

use bus::msg::{BusMessage, Meas, Quality, QualityFlag, QualityKind, WellMeas};
use serde::{Deserialize, Serialize};

use crate::ensure_field;
use crate::shared::toml_file::{self, FieldError, FileError};

/// Version of the tag-map format this build reads.
pub const TAG_MAP_SCHEMA_VERSION: u32 = 1;

/// The tag map: which table column is which signal.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TagMap {
    /// [`TAG_MAP_SCHEMA_VERSION`].
    pub schema_version: u32,
    /// The time column and the table-wide settings.
    pub table: TableSpec,
    /// The published signals by their CONTRACTS.md names: `p_pump_bar`,
    /// `well{i}.q_g_slpm`, `well{i}.q_l_lpm`, `well{i}.p_rh_bar` for every well.
    pub signals: BTreeMap<String, SignalSpec>,
    /// Ground-truth columns (for example the applied valve openings `well{i}.v_o`): read by
    /// scoring code only, never published.
    #[serde(default)]
    pub truth: BTreeMap<String, SignalSpec>,
    /// The setpoints a live source may write (`p_pump_bar`, `well{i}.q_g_slpm`), each with its
    /// OPC UA node and the bounds a write must keep (docs/OPCUA.md). A table takes none.
    #[serde(default)]
    pub setpoints: BTreeMap<String, SetpointSpec>,
}

/// One writable setpoint of a [`TagMap`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SetpointSpec {
    /// The setpoint's OPC UA NodeId (`ns=2;s=FIC-104.SP`).
    pub node: String,
    /// Its unit (see [`Unit`]); the value is written in it.
    pub unit: Unit,
    /// The lowest value a write may set, in that unit.
    pub min: f64,
    /// The highest value a write may set, in that unit.
    pub max: f64,
}

impl SetpointSpec {
    /// A bus-unit value in the setpoint's own unit.
    pub fn from_bus(&self, v: f64, p_atm_bar: f64) -> f64 {
        self.unit.bus_to_unit(v, p_atm_bar)
    }
}

/// Table-wide settings of a [`TagMap`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TableSpec {
    /// The time column.
    pub time_column: String,
    /// Its unit: `s` or `ms` (numbers), or a Parquet timestamp column (any unit).
    #[serde(default = "default_time_unit")]
    pub time_unit: String,
    /// The nominal sampling interval [s].
    pub dt_s: f64,
    /// Atmospheric pressure for gauge readings [bar] (PLANT_MODEL.md: bar g converts with
    /// 1.01325).
    #[serde(default = "default_p_atm")]
    pub p_atm_bar: f64,
    /// A reading repeated for more than this many samples is flagged frozen.
    #[serde(default = "default_frozen")]
    pub frozen_samples: u32,
}

fn default_time_unit() -> String {
    "s".into()
}
fn default_p_atm() -> f64 {
    1.01325
}
fn default_frozen() -> u32 {
    30
}

/// One column of a [`TagMap`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SignalSpec {
    /// Column name in the table (what `plant source TABLE` reads).
    #[serde(default)]
    pub column: Option<String>,
    /// The tag's OPC UA NodeId, in the standard string form (`ns=2;s=PI-104`,
    /// `nsu=urn:rig;s=PI-104`, `ns=3;i=1017`): what `plant source opc.tcp://...` subscribes to
    /// (docs/OPCUA.md).
    #[serde(default)]
    pub node: Option<String>,
    /// The column's unit (see [`Unit`]).
    pub unit: Unit,
    /// Plausible range, in the column's unit; outside it a reading is flagged out of range.
    /// Default: the signal's envelope (docs/DATA_SOURCE.md).
    #[serde(default)]
    pub min: Option<f64>,
    /// Upper end of the plausible range, in the column's unit.
    #[serde(default)]
    pub max: Option<f64>,
}

/// Units a column may have; each converts to the bus unit of its signal.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Unit {
    /// bar absolute.
    #[serde(rename = "bar_a")]
    BarA,
    /// bar gauge (plus `p_atm_bar`).
    #[serde(rename = "bar_g")]
    BarG,
    /// mbar absolute.
    #[serde(rename = "mbar_a")]
    MbarA,
    /// mbar gauge.
    #[serde(rename = "mbar_g")]
    MbarG,
    /// kPa absolute.
    #[serde(rename = "kpa_a")]
    KpaA,
    /// kPa gauge.
    #[serde(rename = "kpa_g")]
    KpaG,
    /// Pa absolute.
    #[serde(rename = "pa_a")]
    PaA,
    /// Liquid flow, L/min.
    #[serde(rename = "l_min")]
    LMin,
    /// Liquid flow, m3/h.
    #[serde(rename = "m3_h")]
    M3H,
    /// Gas flow, standard L/min.
    #[serde(rename = "sl_min")]
    SlMin,
    /// Gas flow, standard m3/h.
    #[serde(rename = "sm3_h")]
    Sm3H,
    /// A fraction 0..1 (valve openings).
    #[serde(rename = "fraction")]
    Fraction,
    /// A percentage 0..100.
    #[serde(rename = "percent")]
    Percent,
}

/// What a signal measures, for unit checks and default ranges.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Pressure,
    LiquidFlow,
    GasFlow,
    Fraction,
}

impl Unit {
    fn kind(self) -> Kind {
        match self {
            Unit::BarA
            | Unit::BarG
            | Unit::MbarA
            | Unit::MbarG
            | Unit::KpaA
            | Unit::KpaG
            | Unit::PaA => Kind::Pressure,
            Unit::LMin | Unit::M3H => Kind::LiquidFlow,
            Unit::SlMin | Unit::Sm3H => Kind::GasFlow,
            Unit::Fraction | Unit::Percent => Kind::Fraction,
        }
    }

    /// A bus-unit value in this unit (the inverse of [`Unit::to_bus`]).
    fn bus_to_unit(self, v: f64, p_atm_bar: f64) -> f64 {
        match self {
            Unit::BarA => v,
            Unit::BarG => v - p_atm_bar,
            Unit::MbarA => v * 1e3,
            Unit::MbarG => (v - p_atm_bar) * 1e3,
            Unit::KpaA => v * 1e2,
            Unit::KpaG => (v - p_atm_bar) * 1e2,
            Unit::PaA => v * 1e5,
            Unit::LMin | Unit::SlMin | Unit::Fraction => v,
            Unit::M3H | Unit::Sm3H => v * 60.0 / 1000.0,
            Unit::Percent => v * 100.0,
        }
    }

    /// The value in the bus unit: bar a, L/min, sL/min, or a fraction.
    fn to_bus(self, v: f64, p_atm_bar: f64) -> f64 {
        match self {
            Unit::BarA => v,
            Unit::BarG => v + p_atm_bar,
            Unit::MbarA => v * 1e-3,
            Unit::MbarG => v * 1e-3 + p_atm_bar,
            Unit::KpaA => v * 1e-2,
            Unit::KpaG => v * 1e-2 + p_atm_bar,
            Unit::PaA => v * 1e-5,
            Unit::LMin | Unit::SlMin | Unit::Fraction => v,
            Unit::M3H | Unit::Sm3H => v * 1000.0 / 60.0,
            Unit::Percent => v * 0.01,
        }
    }
}

fn signal_kind(name: &str) -> Option<Kind> {
    if name == "p_pump_bar" {
        return Some(Kind::Pressure);
    }
    let (_, var) = split_well(name)?;
    match var {
        "q_g_slpm" => Some(Kind::GasFlow),
        "q_l_lpm" => Some(Kind::LiquidFlow),
        "p_rh_bar" => Some(Kind::Pressure),
        _ => None,
    }
}

/// The envelope a reading must lie in unless the tag map says otherwise, in bus units: wide
/// enough for any state of the rig, narrow enough to catch a dead or saturated transmitter.
fn default_range(kind: Kind) -> (f64, f64) {
    match kind {
        Kind::Pressure => (0.5, 10.0),
        Kind::LiquidFlow => (0.0, 60.0),
        Kind::GasFlow => (0.0, 20.0),
        Kind::Fraction => (0.0, 1.0),
    }
}

fn split_well(name: &str) -> Option<(u32, &str)> {
    let (w, var) = name.strip_prefix("well")?.split_once('.')?;
    Some((w.parse().ok()?, var))
}

impl TagMap {
    /// Read and check a tag map; errors name the file and the field.
    pub fn from_file(path: &Path) -> Result<Self, FileError> {
        toml_file::load_checked(path, "tag map", Self::check)
    }

    /// The number of wells the signals describe (1..=n, each with all three readings).
    pub fn n_wells(&self) -> usize {
        self.signals
            .keys()
            .filter_map(|k| split_well(k).map(|(w, _)| w as usize))
            .max()
            .unwrap_or(0)
    }

    /// The published signals in their fixed order: `p_pump_bar`, then per well `q_g_slpm`,
    /// `q_l_lpm`, `p_rh_bar` (the order of [`RecordSample::from_values`]).
    pub fn published_order(&self) -> Vec<String> {
        let mut order = vec!["p_pump_bar".to_string()];
        for w in 1..=self.n_wells() {
            for v in Meas::WELL_VARS {
                order.push(format!("well{w}.{v}"));
            }
        }
        order
    }

    fn check(&self) -> Result<(), FieldError> {
        ensure_field!(
            self.schema_version == TAG_MAP_SCHEMA_VERSION,
            "schema_version",
            "{} is not supported (this build reads {TAG_MAP_SCHEMA_VERSION})",
            self.schema_version
        );
        ensure_field!(
            self.table.dt_s.is_finite() && self.table.dt_s > 0.0,
            "table.dt_s",
            "{} must be a positive number of seconds",
            self.table.dt_s
        );
        ensure_field!(
            matches!(self.table.time_unit.as_str(), "s" | "ms"),
            "table.time_unit",
            "{:?} must be \"s\" or \"ms\"",
            self.table.time_unit
        );
        ensure_field!(
            self.table.p_atm_bar.is_finite() && self.table.p_atm_bar > 0.0,
            "table.p_atm_bar",
            "{} must be positive",
            self.table.p_atm_bar
        );
        for (name, s) in &self.signals {
            let kind = signal_kind(name).ok_or_else(|| {
                FieldError::new(
                    format!("signals.{name:?}"),
                    "not a plant/meas signal (p_pump_bar, well<i>.q_g_slpm, well<i>.q_l_lpm, \
                     well<i>.p_rh_bar)",
                )
            })?;
            ensure_field!(
                s.unit.kind() == kind,
                format!("signals.{name:?}.unit"),
                "{:?} is not a unit of {kind:?}",
                s.unit
            );
            check_range(&format!("signals.{name:?}"), s)?;
            ensure_field!(
                s.column.is_some() || s.node.is_some(),
                format!("signals.{name:?}"),
                "names neither a `column` (a table) nor a `node` (an OPC UA server)"
            );
        }
        let n = self.n_wells();
        ensure_field!(n > 0, "signals", "no well signals (well1.q_g_slpm, ...)");
        let mut missing: Vec<String> = Vec::new();
        if !self.signals.contains_key("p_pump_bar") {
            missing.push("p_pump_bar".into());
        }
        for w in 1..=n {
            for v in Meas::WELL_VARS {
                let k = format!("well{w}.{v}");
                if !self.signals.contains_key(&k) {
                    missing.push(k);
                }
            }
        }
        ensure_field!(
            missing.is_empty(),
            "signals",
            "missing {} (every well needs q_g_slpm, q_l_lpm and p_rh_bar)",
            missing.join(", ")
        );
        for (name, s) in &self.truth {
            check_range(&format!("truth.{name:?}"), s)?;
        }
        for (name, s) in &self.setpoints {
            let field = format!("setpoints.{name:?}");
            let kind = match signal_kind(name) {
                Some(k) if name == "p_pump_bar" || name.ends_with(".q_g_slpm") => k,
                _ => {
                    return Err(FieldError::new(
                        field,
                        "not a setpoint the optimiser moves (p_pump_bar, well<i>.q_g_slpm)",
                    ));
                }
            };
            ensure_field!(
                s.unit.kind() == kind,
                format!("{field}.unit"),
                "{:?} is not a unit of {kind:?}",
                s.unit
            );
            ensure_field!(
                s.min.is_finite() && s.max.is_finite() && s.min < s.max,
                field,
                "min {} must be below max {}, both finite",
                s.min,
                s.max
            );
        }
        Ok(())
    }
}

fn check_range(field: &str, s: &SignalSpec) -> Result<(), FieldError> {
    for (k, v) in [("min", s.min), ("max", s.max)] {
        if let Some(v) = v {
            ensure_field!(
                v.is_finite(),
                format!("{field}.{k}"),
                "{v} is not a finite number"
            );
        }
    }
    if let (Some(lo), Some(hi)) = (s.min, s.max) {
        ensure_field!(lo < hi, field, "min {lo} must be below max {hi}");
    }
    Ok(())
}

/// A table read from a file: column names and rows of optional numbers.
#[derive(Debug, Clone, PartialEq)]
pub struct Table {
    /// Where it came from (for error messages).
    pub path: PathBuf,
    /// Column names, in file order.
    pub columns: Vec<String>,
    /// One entry per data row; `None` for an empty cell, `NaN` or a null.
    pub rows: Vec<Vec<Option<f64>>>,
}

impl Table {
    /// Read a CSV (`.csv`) or Parquet (`.parquet`, `.pq`) file.
    pub fn read(path: &Path) -> anyhow::Result<Self> {
        match path.extension().and_then(|e| e.to_str()) {
            Some("csv") => Self::read_csv(path),
            Some("parquet" | "pq") => Self::read_parquet(path),
            _ => bail!(
                "{}: unknown table format (expected .csv or .parquet)",
                path.display()
            ),
        }
    }

    fn read_csv(path: &Path) -> anyhow::Result<Self> {
        let mut rd = csv::ReaderBuilder::new()
            .trim(csv::Trim::All)
            .comment(Some(b'#'))
            .from_path(path)
            .with_context(|| format!("reading {}", path.display()))?;
        let columns: Vec<String> = rd
            .headers()
            .with_context(|| format!("{}: reading the header row", path.display()))?
            .iter()
            .map(str::to_string)
            .collect();
        let mut rows = Vec::new();
        for rec in rd.records() {
            let rec = rec.with_context(|| format!("{}: reading a row", path.display()))?;
            // The file's own line number: what a user finds in an editor.
            let line = rec.position().map_or(0, |p| p.line());
            let mut row = Vec::with_capacity(columns.len());
            for (j, cell) in rec.iter().enumerate() {
                let col = columns.get(j).map_or("?", String::as_str);
                row.push(
                    parse_cell(cell).with_context(|| {
                        format!("{}: line {line}, column {col:?}", path.display())
                    })?,
                );
            }
            ensure!(
                row.len() == columns.len(),
                "{}: line {line}: {} cells, the header has {}",
                path.display(),
                row.len(),
                columns.len()
            );
            rows.push(row);
        }
        Ok(Self {
            path: path.to_path_buf(),
            columns,
            rows,
        })
    }

    fn read_parquet(path: &Path) -> anyhow::Result<Self> {
        use parquet::file::reader::{FileReader, SerializedFileReader};
        use parquet::record::Field;
        let file =
            std::fs::File::open(path).with_context(|| format!("reading {}", path.display()))?;
        let reader = SerializedFileReader::new(file)
            .with_context(|| format!("{}: not a readable Parquet file", path.display()))?;
        let columns: Vec<String> = reader
            .metadata()
            .file_metadata()
            .schema_descr()
            .columns()
            .iter()
            .map(|c| c.name().to_string())
            .collect();
        let mut rows = Vec::new();
        let iter = reader
            .get_row_iter(None)
            .with_context(|| format!("{}: reading rows", path.display()))?;
        for (i, row) in iter.enumerate() {
            let row = row.with_context(|| format!("{}: row {}", path.display(), i + 1))?;
            let mut out = Vec::with_capacity(columns.len());
            for (name, field) in row.get_column_iter() {
                let v = match field {
                    Field::Null => None,
                    Field::Double(v) => Some(*v),
                    Field::Float(v) => Some(f64::from(*v)),
                    Field::Int(v) => Some(f64::from(*v)),
                    Field::Long(v) => Some(*v as f64),
                    Field::Short(v) => Some(f64::from(*v)),
                    Field::UInt(v) => Some(f64::from(*v)),
                    Field::ULong(v) => Some(*v as f64),
                    // Timestamps become seconds since the epoch.
                    Field::TimestampMillis(v) => Some(*v as f64 * 1e-3),
                    Field::TimestampMicros(v) => Some(*v as f64 * 1e-6),
                    other => bail!(
                        "{}: row {}, column {name:?}: {other:?} is not a number",
                        path.display(),
                        i + 1
                    ),
                };
                out.push(v.filter(|x| !x.is_nan()));
            }
            rows.push(out);
        }
        Ok(Self {
            path: path.to_path_buf(),
            columns,
            rows,
        })
    }

    fn column(&self, field: &str, name: &str) -> anyhow::Result<usize> {
        self.columns
            .iter()
            .position(|c| c == name)
            .with_context(|| {
                format!(
                    "{field}: column {name:?} is not in {} (its columns: {})",
                    self.path.display(),
                    self.columns.join(", ")
                )
            })
    }
}

fn parse_cell(cell: &str) -> anyhow::Result<Option<f64>> {
    if cell.is_empty() || matches!(cell, "NaN" | "nan" | "NA" | "null" | "-") {
        return Ok(None);
    }
    let v: f64 = cell
        .parse()
        .map_err(|_| anyhow::anyhow!("{cell:?} is not a number"))?;
    Ok((!v.is_nan()).then_some(v))
}

/// What [`Record::load`] found wrong, in counts.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct QualityReport {
    /// Data rows in the table.
    pub rows_read: u64,
    /// Samples the record yields.
    pub samples: u64,
    /// Rows dropped: no time value.
    pub rows_without_time: u64,
    /// Rows dropped: the same time as the row before.
    pub repeated_time: u64,
    /// Rows dropped: a time before the row before.
    pub time_going_back: u64,
    /// Rows dropped at the start, before every signal had a good value.
    pub leading_rows_dropped: u64,
    /// Samples after a gap of more than 1.5 sampling intervals.
    pub gaps: u64,
    /// Flagged readings per signal and kind (`well1.q_l_lpm` -> `missing` -> count).
    pub flags: BTreeMap<String, BTreeMap<String, u64>>,
}

/// One sample of a record, in bus units.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordSample {
    /// Seconds since the record's first sample.
    pub t_s: f64,
    /// P_pump [bar a].
    pub p_pump_bar: f64,
    /// Per well: Q_g [sL/min], Q_l [L/min], P_rh [bar a].
    pub wells: Vec<[f64; 3]>,
    /// Quality flags of this sample.
    pub flags: Vec<QualityFlag>,
    /// Ground-truth columns (scoring only), in their bus units; `None` where missing.
    pub truth: BTreeMap<String, Option<f64>>,
}

impl RecordSample {
    /// A sample from its values in [`TagMap::published_order`] (bus units), no ground truth.
    pub fn from_values(t_s: f64, v: &[f64], flags: Vec<QualityFlag>) -> Self {
        Self {
            t_s,
            p_pump_bar: v[0],
            wells: v[1..].chunks_exact(3).map(|w| [w[0], w[1], w[2]]).collect(),
            flags,
            truth: BTreeMap::new(),
        }
    }

    /// The `plant/meas` message of this sample (sensors only, the flags attached).
    pub fn to_meas(&self, run_id: &str, seq: u64) -> Meas {
        Meas {
            schema_version: Meas::SCHEMA_VERSION,
            run_id: run_id.to_string(),
            seq,
            t_s: self.t_s,
            p_pump_bar: self.p_pump_bar,
            wells: self
                .wells
                .iter()
                .enumerate()
                .map(|(i, w)| WellMeas {
                    well: i as u32 + 1,
                    q_g_slpm: w[0],
                    q_l_lpm: w[1],
                    p_rh_bar: w[2],
                })
                .collect(),
            truth: None,
            quality: (!self.flags.is_empty()).then(|| Quality {
                flags: self.flags.clone(),
            }),
        }
    }
}

/// A recorded run: the samples a data source publishes, and what was wrong with the file.
#[derive(Debug, Clone, PartialEq)]
pub struct Record {
    /// The tag map it was read with.
    pub tags: TagMap,
    /// The samples, in time order.
    pub samples: Vec<RecordSample>,
    /// Counts of every problem found.
    pub report: QualityReport,
}

/// One signal's data-quality state while reading, whatever the source (a table's column, an
/// OPC UA tag): the last good value, held in place of a bad one, and the repeat count that
/// flags a frozen reading.
#[derive(Debug, Clone)]
pub struct SignalQuality {
    /// The signal's CONTRACTS.md name.
    pub name: String,
    unit: Unit,
    p_atm_bar: f64,
    range: (f64, f64),
    frozen_after: u32,
    last_good: Option<f64>,
    last_raw: Option<f64>,
    repeats: u32,
}

impl SignalQuality {
    /// The state of signal `name` read with `spec`, under the table-wide settings.
    pub fn new(name: &str, spec: &SignalSpec, table: &TableSpec) -> Self {
        let p_atm = table.p_atm_bar;
        let (lo, hi) = default_range(spec.unit.kind());
        Self {
            name: name.to_string(),
            unit: spec.unit,
            p_atm_bar: p_atm,
            range: (
                spec.min.map_or(lo, |v| spec.unit.to_bus(v, p_atm)),
                spec.max.map_or(hi, |v| spec.unit.to_bus(v, p_atm)),
            ),
            frozen_after: table.frozen_samples,
            last_good: None,
            last_raw: None,
            repeats: 0,
        }
    }

    /// A reading in the column's unit (`None`: no value): the value to publish in the bus
    /// unit (the last good one, held, when this one is missing or out of range; `None` until
    /// there has been a good one) and its flag.
    pub fn take(&mut self, raw: Option<f64>) -> (Option<f64>, Option<QualityKind>) {
        let bus = raw.map(|v| self.unit.to_bus(v, self.p_atm_bar));
        let kind = match bus {
            None => Some(QualityKind::Missing),
            Some(v) if !(self.range.0..=self.range.1).contains(&v) => Some(QualityKind::OutOfRange),
            Some(_) => None,
        };
        match (raw, self.last_raw) {
            (Some(a), Some(b)) if a == b => self.repeats += 1,
            _ => self.repeats = 0,
        }
        self.last_raw = raw;
        match kind {
            Some(k) => (self.last_good, Some(k)),
            None => {
                self.last_good = bus;
                let frozen = (self.repeats >= self.frozen_after).then_some(QualityKind::Frozen);
                (bus, frozen)
            }
        }
    }

    /// No usable reading (`kind`: bad, stale): the last good value, held, and the flag.
    pub fn hold(&mut self, kind: QualityKind) -> (Option<f64>, Option<QualityKind>) {
        (self.last_good, Some(kind))
    }

    /// The last reading taken, in the column's unit.
    pub fn last_raw(&self) -> Option<f64> {
        self.last_raw
    }
}

impl Record {
    /// The tag map beside a table: `NAME.tags.toml` for `NAME.csv` / `NAME.parquet`.
    pub fn tags_beside(table: &Path) -> PathBuf {
        table.with_extension("tags.toml")
    }

    /// Read a table with its tag map.
    pub fn load(table: &Path, tags: &Path) -> anyhow::Result<Self> {
        let tag_map = TagMap::from_file(tags)?;
        let t = Table::read(table)?;
        Self::from_table(&t, tag_map, tags)
    }

    /// Build the samples from a table already read.
    pub fn from_table(t: &Table, tags: TagMap, tags_path: &Path) -> anyhow::Result<Self> {
        let field = |f: String| format!("tag map {}: {f}", tags_path.display());
        let time_col = t.column(&field("table.time_column".into()), &tags.table.time_column)?;
        let p_atm = tags.table.p_atm_bar;
        let column = |name: &str, spec: &SignalSpec, what: &str| -> anyhow::Result<usize> {
            let f = field(format!("{what}.{name}.column"));
            let c = spec.column.as_deref().with_context(|| {
                format!("{f}: missing (a table source reads each signal's `column`)")
            })?;
            t.column(&f, c)
        };
        let order = tags.published_order();
        let mut sig: Vec<(usize, SignalQuality)> = order
            .iter()
            .map(|n| {
                let spec = &tags.signals[n];
                Ok((
                    column(n, spec, "signals")?,
                    SignalQuality::new(n, spec, &tags.table),
                ))
            })
            .collect::<anyhow::Result<_>>()?;
        let truth_cols: Vec<(String, usize, SignalSpec)> = tags
            .truth
            .iter()
            .map(|(n, s)| Ok((n.clone(), column(n, s, "truth")?, s.clone())))
            .collect::<anyhow::Result<_>>()?;
        let time_scale = if tags.table.time_unit == "ms" {
            1e-3
        } else {
            1.0
        };
        let dt = tags.table.dt_s;

        let mut report = QualityReport {
            rows_read: t.rows.len() as u64,
            ..QualityReport::default()
        };
        let flag_count = |report: &mut QualityReport, s: &str, k: QualityKind| {
            let kind = serde_json::to_value(k)
                .ok()
                .and_then(|v| v.as_str().map(str::to_string))
                .unwrap_or_default();
            *report
                .flags
                .entry(s.to_string())
                .or_default()
                .entry(kind)
                .or_default() += 1;
        };
        let mut samples: Vec<RecordSample> = Vec::new();
        let mut t_first: Option<f64> = None;
        let mut t_prev: Option<f64> = None;
        for row in &t.rows {
            let Some(time) = row[time_col].map(|v| v * time_scale) else {
                report.rows_without_time += 1;
                continue;
            };
            if let Some(p) = t_prev {
                if time == p {
                    report.repeated_time += 1;
                    continue;
                }
                if time < p {
                    report.time_going_back += 1;
                    continue;
                }
            }
            let mut flags = Vec::new();
            let mut values = Vec::with_capacity(sig.len());
            for (col, s) in sig.iter_mut() {
                let (value, kind) = s.take(row[*col]);
                if let Some(k) = kind {
                    flags.push(QualityFlag {
                        signal: s.name.clone(),
                        kind: k,
                    });
                }
                values.push(value);
            }
            // Until every signal has had a good value there is nothing to hold.
            if values.iter().any(Option::is_none) {
                report.leading_rows_dropped += 1;
                t_prev = Some(time);
                continue;
            }
            if let Some(p) = t_prev
                && !samples.is_empty()
                && time - p > 1.5 * dt
            {
                flags.push(QualityFlag {
                    signal: "t_s".into(),
                    kind: QualityKind::Gap,
                });
                report.gaps += 1;
            }
            t_prev = Some(time);
            for f in &flags {
                if f.kind != QualityKind::Gap {
                    flag_count(&mut report, &f.signal, f.kind);
                }
            }
            let t0 = *t_first.get_or_insert(time);
            let v: Vec<f64> = values.into_iter().flatten().collect();
            let truth = truth_cols
                .iter()
                .map(|(n, c, s)| (n.clone(), row[*c].map(|v| s.unit.to_bus(v, p_atm))))
                .collect();
            let mut sample = RecordSample::from_values(time - t0, &v, flags);
            sample.truth = truth;
            samples.push(sample);
        }
        report.samples = samples.len() as u64;
        ensure!(
            !samples.is_empty(),
            "{}: no usable sample ({} rows read; {} without time, {} before every signal had a \
             good value)",
            t.path.display(),
            report.rows_read,
            report.rows_without_time,
            report.leading_rows_dropped
        );
        // Every published message must pass the bus's own checks.
        if let Some(bad) = samples[0].to_meas("check", 0).non_finite() {
            bail!("{}: first sample has a non-finite {bad}", t.path.display());
        }
        Ok(Self {
            tags,
            samples,
            report,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TAGS: &str = r#"
schema_version = 1
[table]
time_column = "time_s"
dt_s = 1.0
frozen_samples = 3
[signals]
p_pump_bar = { column = "PI-104", unit = "bar_g" }
"well1.q_g_slpm" = { column = "FIC-104", unit = "sl_min" }
"well1.q_l_lpm" = { column = "FI-101", unit = "l_min", min = 0.0, max = 20.0 }
"well1.p_rh_bar" = { column = "PI-101", unit = "mbar_g" }
[truth]
"well1.v_o" = { column = "dist1", unit = "fraction" }
"#;

    fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    fn load(csv: &str) -> anyhow::Result<Record> {
        let dir = tempfile::tempdir().unwrap();
        let tags = write(dir.path(), "r.tags.toml", TAGS);
        let table = write(dir.path(), "r.csv", csv);
        Record::load(&table, &tags)
    }

    #[test]
    fn a_setpoint_written_in_its_unit_reads_back_as_the_bus_value() {
        use Unit::*;
        for u in [
            BarA, BarG, MbarA, MbarG, KpaA, KpaG, PaA, LMin, M3H, SlMin, Sm3H, Fraction, Percent,
        ] {
            let v = 1.7;
            let back = u.to_bus(u.bus_to_unit(v, 1.01325), 1.01325);
            assert!((back - v).abs() < 1e-12, "{u:?}: {back}");
        }
    }

    #[test]
    fn units_convert_and_gauges_add_the_atmosphere() {
        let r = load("time_s,PI-104,FIC-104,FI-101,PI-101,dist1\n10,0.285,2.5,7.39,6,0.8\n11,0.285,2.6,7.40,7,0.8\n").unwrap();
        assert_eq!(r.samples.len(), 2);
        let s = &r.samples[1];
        assert_eq!(s.t_s, 1.0);
        assert!((s.p_pump_bar - 1.29825).abs() < 1e-12);
        assert!((s.wells[0][2] - 1.02025).abs() < 1e-12);
        assert_eq!(s.wells[0][1], 7.40);
        assert_eq!(s.truth["well1.v_o"], Some(0.8));
        let m = s.to_meas("r", 1);
        assert!(m.truth.is_none() && m.quality.is_none());
        assert_eq!(m.value("well1.q_g_slpm"), Some(2.6));
    }

    #[test]
    fn missing_and_out_of_range_readings_hold_the_last_good_value_and_are_flagged() {
        let r = load(
            "time_s,PI-104,FIC-104,FI-101,PI-101,dist1\n\
             0,0.285,2.5,7.0,6,0.8\n\
             1,0.285,2.5,,6,0.8\n\
             2,0.285,2.5,99,6,0.8\n\
             3,0.285,2.5,7.2,6,0.8\n",
        )
        .unwrap();
        let q: Vec<f64> = r.samples.iter().map(|s| s.wells[0][1]).collect();
        assert_eq!(q, [7.0, 7.0, 7.0, 7.2]);
        let m1 = r.samples[1].to_meas("r", 1);
        assert!(m1.is_flagged("well1.q_l_lpm") && !m1.is_flagged("well1.p_rh_bar"));
        assert!(r.samples[2].to_meas("r", 2).is_flagged("well1.q_l_lpm"));
        assert!(!r.samples[3].to_meas("r", 3).is_flagged("well1.q_l_lpm"));
        assert_eq!(r.report.flags["well1.q_l_lpm"]["missing"], 1);
        assert_eq!(r.report.flags["well1.q_l_lpm"]["out_of_range"], 1);
        // PI-101 repeated for 4 samples: frozen once it exceeds frozen_samples = 3.
        assert_eq!(r.report.flags["well1.p_rh_bar"]["frozen"], 1);
    }

    #[test]
    fn gaps_repeats_and_leading_blanks_are_counted_not_fatal() {
        let r = load(
            "time_s,PI-104,FIC-104,FI-101,PI-101,dist1\n\
             0,0.285,,7.0,6,0.8\n\
             1,0.285,2.5,7.0,6,0.8\n\
             1,0.285,2.5,7.0,6,0.8\n\
             0.5,0.285,2.5,7.0,6,0.8\n\
             ,0.285,2.5,7.0,6,0.8\n\
             5,0.285,2.5,7.1,5,0.8\n",
        )
        .unwrap();
        assert_eq!(r.report.leading_rows_dropped, 1);
        assert_eq!(r.report.repeated_time, 1);
        assert_eq!(r.report.time_going_back, 1);
        assert_eq!(r.report.rows_without_time, 1);
        assert_eq!(r.report.gaps, 1);
        assert_eq!(r.samples.len(), 2);
        assert_eq!(r.samples[1].t_s, 4.0);
        assert!(
            r.samples[1]
                .flags
                .iter()
                .any(|f| f.kind == QualityKind::Gap)
        );
    }

    #[test]
    fn a_malformed_cell_names_the_file_line_and_column() {
        let e = load("time_s,PI-104,FIC-104,FI-101,PI-101,dist1\n0,0.285,2.5,7.0,6,0.8\n1,0.285,2.5,seven,6,0.8\n")
            .unwrap_err();
        let msg = format!("{e:#}");
        assert!(
            msg.contains("r.csv") && msg.contains("line 3") && msg.contains("\"FI-101\""),
            "{msg}"
        );
        assert!(msg.contains("\"seven\" is not a number"), "{msg}");
    }

    #[test]
    fn a_tag_map_naming_a_missing_column_or_a_wrong_unit_says_so() {
        let e =
            load("time_s,PI-104,FIC-104,FI-1O1,PI-101,dist1\n0,0.285,2.5,7.0,6,0.8\n").unwrap_err();
        let msg = format!("{e:#}");
        assert!(msg.contains("\"FI-101\" is not in"), "{msg}");
        let dir = tempfile::tempdir().unwrap();
        let bad = TAGS.replace(r#"unit = "l_min", min"#, r#"unit = "bar_a", min"#);
        let e = TagMap::from_file(&write(dir.path(), "t.toml", &bad)).unwrap_err();
        assert!(format!("{e:#}").contains("well1.q_l_lpm"), "{e:#}");
        let no_prh = TAGS.replace("\"well1.p_rh_bar\"", "\"well1.p_rhx\"");
        let e = TagMap::from_file(&write(dir.path(), "u.toml", &no_prh)).unwrap_err();
        assert!(format!("{e:#}").contains("well1.p_rhx"), "{e:#}");
    }
}
