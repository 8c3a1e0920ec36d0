//! `offline_train._native`: the Rust side of the offline trainer.
//!
//! Thin glue, numpy in and out, the GIL released (`Python::detach`) around all Rust work:
//!
//! - [`simulate_batch`]: plant_sim's batch simulation of many piecewise-constant experiments
//!   in parallel, into one float64 numpy column per variable.
//! - [`simulate_inputs`]: one noise-free run of the plant model on recorded inputs (the
//!   calibration's forward model), on a physics file's parameters.
//! - [`normalize_physics`]: a physics file parsed and validated by plant_sim, every default
//!   filled in.
//! - [`PyPosterior`] (`Posterior` in Python): twin_core's posterior loader and batched
//!   ensemble evaluator, for parity tests against torch and offline analysis.
//! - [`push_posterior`]: the bus crate's client for the twin's `twin/posterior` queryable.
//! - [`allocate_field`], [`synthetic_field`]: the field_alloc crate's lift-gas allocation of
//!   a field (JSON in and out), for scripts/bench_field_alloc.py and its tests against scipy
//!   and HiGHS.
//!
//! Every error from Rust is raised as `offline_train._native.NativeError` carrying the Rust
//! error's message (it names the field, tensor or experiment and the problem); a push the twin
//! refuses raises its subclass `PushRejected` with the twin's reason, no twin answering raises
//! `TimeoutError`, and nothing listening at the endpoint `ConnectionError`.

use std::path::PathBuf;

use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2};
use plant_sim::batch::{BatchOptions, doe_experiments};
use plant_sim::model::PA_PER_BAR;
use plant_sim::{Inputs, IntegratorOptions, N_WELLS, PhysicsFile};
use pyo3::create_exception;
use pyo3::exceptions::PyException;
use pyo3::prelude::*;
use pyo3::types::PyDict;

create_exception!(
    _native,
    NativeError,
    PyException,
    "An error reported by the Rust side (plant simulation or posterior)."
);

create_exception!(
    _native,
    PushRejected,
    NativeError,
    "The twin refused a posterior push; the message is its reason (the old posterior keeps serving)."
);

fn err(e: impl std::fmt::Display) -> PyErr {
    NativeError::new_err(e.to_string())
}

/// The parameters and noise levels of a physics file's TOML text (plant_sim's parser: errors
/// name the field); `None`: the rig's nominal ones.
fn physics_of(text: Option<&str>) -> PyResult<PhysicsFile> {
    match text {
        Some(t) => PhysicsFile::from_toml_str(t).map_err(|e| err(format!("physics: {e}"))),
        None => Ok(PhysicsFile::nominal()),
    }
}

/// One `Inputs` per row of `q_g_slpm [N, 3]` (sL/min), `p_pump_bar [N]` (bar a) and
/// `v_o [N, 3]`; the error names the array whose shape is wrong.
fn input_rows(
    q_g_slpm: &PyReadonlyArray2<'_, f64>,
    p_pump_bar: &PyReadonlyArray1<'_, f64>,
    v_o: &PyReadonlyArray2<'_, f64>,
) -> PyResult<Vec<Inputs>> {
    let (q, p, v) = (q_g_slpm.as_array(), p_pump_bar.as_array(), v_o.as_array());
    let n = p.len();
    for (name, shape) in [("q_g_slpm", q.shape()), ("v_o", v.shape())] {
        if shape != [n, N_WELLS] {
            return Err(err(format!(
                "{name}: expected shape [{n}, 3], found {shape:?}"
            )));
        }
    }
    if n == 0 {
        return Err(err("need at least one row of inputs"));
    }
    Ok((0..n)
        .map(|k| inputs_of(&q.row(k).to_vec(), p[k], &v.row(k).to_vec()))
        .collect())
}

fn inputs_of(q: &[f64], p_bar: f64, v: &[f64]) -> Inputs {
    Inputs {
        q_g_slpm: [q[0], q[1], q[2]],
        p_pump_pa: p_bar * PA_PER_BAR,
        v_o: [v[0], v[1], v[2]],
    }
}

/// Simulate N experiments of piecewise-constant inputs with plant_sim's batch API.
///
/// `physics_toml`: a physics file's text (docs/CALIBRATION.md) whose parameters and sensor
/// noise the simulation uses; `None`, the rig's nominal ones.
///
/// `q_g_slpm [N, 3]` (sL/min), `p_pump_bar [N]` (bar a), `v_o [N, 3]` (0..1): the inputs of
/// each experiment, held for `n_samples` samples of `dt_s`.  Experiment j starts at the steady
/// state of experiment j-1's inputs (j = 0: of the `start_*` inputs, by default the rig's
/// operating point with experiment 0's valve openings): the paper's chained step design, in
/// parallel over experiments (`plant_sim::doe_experiments`).
/// Returns a dict of float64 columns, one row per sample: `experiment` and the CONTRACTS.md
/// names (`t_s` counts from each experiment's start).
#[pyfunction]
#[pyo3(signature = (
    q_g_slpm, p_pump_bar, v_o, n_samples, dt_s=1.0, noise=false, seed=0,
    start_q_g_slpm=None, start_p_pump_bar=None, substeps=1, newton_max_iter=10, max_halvings=6,
    threads=None, physics_toml=None
))]
#[allow(clippy::too_many_arguments)]
fn simulate_batch<'py>(
    py: Python<'py>,
    q_g_slpm: PyReadonlyArray2<'py, f64>,
    p_pump_bar: PyReadonlyArray1<'py, f64>,
    v_o: PyReadonlyArray2<'py, f64>,
    n_samples: usize,
    dt_s: f64,
    noise: bool,
    seed: u64,
    start_q_g_slpm: Option<[f64; 3]>,
    start_p_pump_bar: Option<f64>,
    substeps: u32,
    newton_max_iter: usize,
    max_halvings: u32,
    threads: Option<usize>,
    physics_toml: Option<&str>,
) -> PyResult<Bound<'py, PyDict>> {
    let physics = physics_of(physics_toml)?;
    let design = input_rows(&q_g_slpm, &p_pump_bar, &v_o)?;
    if n_samples == 0 {
        return Err(err("need n_samples >= 1"));
    }
    let mut start = Inputs::rig();
    start.v_o = design[0].v_o;
    if let Some(qs) = start_q_g_slpm {
        start.q_g_slpm = qs;
    }
    if let Some(pb) = start_p_pump_bar {
        start.p_pump_pa = pb * PA_PER_BAR;
    }
    let mut integrator = IntegratorOptions {
        substeps,
        max_halvings,
        ..IntegratorOptions::default()
    };
    integrator.newton.max_iter = newton_max_iter;
    let opts = BatchOptions {
        dt_s,
        params: physics.plant,
        noise_levels: physics.sensor_noise,
        integrator,
        noise,
        seed,
        threads,
        ..BatchOptions::default()
    };
    let experiments = doe_experiments(start, &design, n_samples);
    let ds = py
        .detach(|| plant_sim::simulate_batch(&experiments, &opts, &|_| {}))
        .map_err(err)?;
    let d = PyDict::new(py);
    for (c, name) in ds.columns.iter().enumerate() {
        let col = ds.data[c * ds.n_rows..(c + 1) * ds.n_rows].to_vec();
        d.set_item(name, col.into_pyarray(py))?;
    }
    Ok(d)
}

/// One noise-free run of the plant model on recorded inputs, the calibration's forward model.
///
/// Row k of `q_g_slpm [N, 3]` (sL/min), `p_pump_bar [N]` (bar a) and `v_o [N, 3]` holds the
/// inputs applied over [t_k, t_k+1), as in a record; the run starts at the steady state of
/// row 0. Returns `well{i}.q_l_lpm` and `well{i}.p_rh_bar` (bar a), row k the reading at t_k
/// (row 0: the steady state), on the parameters of `physics_toml` (nominal when `None`).
#[pyfunction]
#[pyo3(signature = (q_g_slpm, p_pump_bar, v_o, dt_s=1.0, physics_toml=None))]
fn simulate_inputs<'py>(
    py: Python<'py>,
    q_g_slpm: PyReadonlyArray2<'py, f64>,
    p_pump_bar: PyReadonlyArray1<'py, f64>,
    v_o: PyReadonlyArray2<'py, f64>,
    dt_s: f64,
    physics_toml: Option<&str>,
) -> PyResult<Bound<'py, PyDict>> {
    let physics = physics_of(physics_toml)?;
    let rows = input_rows(&q_g_slpm, &p_pump_bar, &v_o)?;
    let n = rows.len();
    if !(dt_s.is_finite() && dt_s > 0.0) {
        return Err(err(format!("dt_s must be > 0, got {dt_s}")));
    }
    let rho_l = physics.plant.rho_l_kg_m3;
    let out = py
        .detach(|| -> Result<Vec<[f64; 2 * N_WELLS]>, plant_sim::SimError> {
            let mut plant = plant_sim::Plant::at_steady_state(
                physics.plant,
                rows[0],
                dt_s,
                IntegratorOptions::default(),
            )?;
            let read = |plant: &plant_sim::Plant| -> [f64; 2 * N_WELLS] {
                std::array::from_fn(|c| {
                    let a = plant.well(c % N_WELLS).alg;
                    if c < N_WELLS {
                        a.w_l / rho_l * 60_000.0
                    } else {
                        a.p_rh / PA_PER_BAR
                    }
                })
            };
            let mut out = Vec::with_capacity(n);
            out.push(read(&plant));
            for u in &rows[..n - 1] {
                plant.step(u)?;
                out.push(read(&plant));
            }
            Ok(out)
        })
        .map_err(err)?;
    let d = PyDict::new(py);
    for i in 0..N_WELLS {
        let col = |c: usize| out.iter().map(|r| r[c]).collect::<Vec<f64>>();
        d.set_item(format!("well{}.q_l_lpm", i + 1), col(i).into_pyarray(py))?;
        d.set_item(
            format!("well{}.p_rh_bar", i + 1),
            col(N_WELLS + i).into_pyarray(py),
        )?;
    }
    Ok(d)
}

/// A physics file's text parsed and validated by plant_sim and written back with every field
/// (defaults filled in); raises NativeError naming the field at fault.
/// `twin_core::band::interval_score` over arrays (the scorecards' interval score, for the
/// cross-check against scoringrules).
#[pyfunction]
fn interval_score<'py>(
    py: Python<'py>,
    y: PyReadonlyArray1<'py, f64>,
    lower: PyReadonlyArray1<'py, f64>,
    upper: PyReadonlyArray1<'py, f64>,
    alpha: f64,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let (y, l, u) = (y.as_slice()?, lower.as_slice()?, upper.as_slice()?);
    if l.len() != y.len() || u.len() != y.len() {
        return Err(NativeError::new_err(format!(
            "interval_score: y, lower and upper have {}, {} and {} values",
            y.len(),
            l.len(),
            u.len()
        )));
    }
    if !(alpha > 0.0 && alpha < 1.0) {
        return Err(NativeError::new_err(format!(
            "interval_score: alpha {alpha} is not in (0, 1)"
        )));
    }
    let out: Vec<f64> = (0..y.len())
        .map(|i| twin_core::band::interval_score(y[i], l[i], u[i], alpha))
        .collect();
    Ok(out.into_pyarray(py))
}

#[pyfunction]
fn normalize_physics(text: &str) -> PyResult<String> {
    Ok(physics_of(Some(text))?.to_toml_string())
}

/// A validated posterior (twin_core's loader), evaluated in float64.
#[pyclass(name = "Posterior", frozen)]
#[derive(Debug)]
struct PyPosterior {
    inner: twin_core::Posterior<f64>,
}

#[pymethods]
impl PyPosterior {
    /// Load and validate a posterior file.
    #[staticmethod]
    fn from_file(py: Python<'_>, path: PathBuf) -> PyResult<Self> {
        let inner = py
            .detach(|| twin_core::Posterior::<f64>::from_file(&path))
            .map_err(err)?;
        Ok(Self { inner })
    }

    /// Validate safetensors bytes.
    #[staticmethod]
    fn from_bytes(py: Python<'_>, data: &[u8]) -> PyResult<Self> {
        let inner = py
            .detach(|| twin_core::Posterior::<f64>::from_bytes(data))
            .map_err(err)?;
        Ok(Self { inner })
    }

    /// Number of ensemble members.
    #[getter]
    fn k(&self) -> usize {
        self.inner.k
    }

    /// dtype of the file (`F32` or `F64`).
    #[getter]
    fn file_dtype(&self) -> String {
        self.inner.file_dtype.clone()
    }

    /// The spec document as JSON text.
    #[getter]
    fn spec_json(&self) -> String {
        self.inner.spec.to_json()
    }

    /// Network names in file order.
    #[getter]
    fn net_names(&self) -> Vec<String> {
        self.inner
            .spec
            .networks
            .iter()
            .map(|n| n.name.clone())
            .collect()
    }

    /// Predictions `[n, K]` (physical units) of network `net` on raw regressors `rows [n, n_0]`.
    fn predict_batch<'py>(
        &self,
        py: Python<'py>,
        net: &str,
        rows: PyReadonlyArray2<'py, f64>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let idx = self
            .inner
            .net_index(net)
            .ok_or_else(|| err(format!("net: no network named {net:?} in the posterior")))?;
        let n0 = self.inner.spec.networks[idx].n_inputs();
        let a = rows.as_array();
        if a.ncols() != n0 {
            return Err(err(format!(
                "rows: network {net} takes {n0} regressors, got shape {:?}",
                a.shape()
            )));
        }
        let n = a.nrows();
        let flat: Vec<f64> = a.iter().copied().collect();
        let p = &self.inner;
        let out = py
            .detach(|| twin_core::predict_batch(p, idx, &flat))
            .map_err(err)?;
        let arr = Array2::from_shape_vec((n, p.k), out).map_err(err)?;
        Ok(arr.into_pyarray(py))
    }
}

/// Push a posterior to a running twin and return the version it now serves.
///
/// `path_or_bytes`: a safetensors file path or its bytes. `signature`: the signature document
/// (`bus::signing::PosteriorSignature` JSON, what `offline_train.signing.sign` returns), sent
/// as the query's attachment; the twin rejects an unsigned push. Connects to `connect` (a zenoh
/// endpoint, `tcp/HOST:PORT`), queries `gaslift/<site>/twin/posterior` and waits up to
/// `timeout_s` for the answer. Raises `PushRejected` with the twin's reason, `TimeoutError`
/// when nothing listens at `connect` or no twin answers, `NativeError` otherwise.
#[pyfunction]
#[pyo3(signature = (path_or_bytes, connect = bus::DEFAULT_ENDPOINT, site = bus::DEFAULT_SITE, timeout_s = 10.0, signature = None))]
fn push_posterior(
    py: Python<'_>,
    path_or_bytes: &Bound<'_, PyAny>,
    connect: &str,
    site: &str,
    timeout_s: f64,
    signature: Option<&[u8]>,
) -> PyResult<u64> {
    let signature = signature
        .map(bus::signing::PosteriorSignature::from_json)
        .transpose()
        .map_err(err)?;
    if !(timeout_s.is_finite() && timeout_s > 0.0) {
        return Err(err(format!("timeout_s must be positive, got {timeout_s}")));
    }
    let bytes: Vec<u8> = if let Ok(b) = path_or_bytes.cast::<pyo3::types::PyBytes>() {
        b.as_bytes().to_vec()
    } else {
        let path: PathBuf = path_or_bytes
            .extract()
            .map_err(|_| err("path_or_bytes: expected bytes or a path (str or os.PathLike)"))?;
        py.detach(|| std::fs::read(&path))
            .map_err(|e| err(format!("{}: {e}", path.display())))?
    };
    let timeout = std::time::Duration::from_secs_f64(timeout_s);
    let keys = bus::Keys::new(site).map_err(err)?;
    let outcome = py.detach(|| -> Result<bus::msg::PushOutcome, bus::BusError> {
        let session = bus::open_tool(connect, timeout)?;
        bus::Bus::from_session(session, keys).push_posterior(bytes, signature.as_ref(), timeout)
    });
    match outcome {
        Ok(bus::msg::PushOutcome::Accepted { version }) => Ok(version),
        Ok(bus::msg::PushOutcome::Rejected { reason }) => Err(PushRejected::new_err(reason)),
        Err(e @ bus::BusError::Query { .. }) => {
            Err(pyo3::exceptions::PyTimeoutError::new_err(e.to_string()))
        }
        Err(e @ bus::BusError::Zenoh { .. }) => {
            Err(pyo3::exceptions::PyConnectionError::new_err(e.to_string()))
        }
        Err(e) => Err(err(e)),
    }
}

/// The field decision of a problem (field_alloc's `Problem` as JSON) as JSON: the
/// allocation, ranked moves, active limits with shadow prices. A bad problem raises
/// NativeError naming the field.
#[pyfunction]
fn allocate_field(py: Python<'_>, problem_json: &str) -> PyResult<String> {
    let problem: field_alloc::Problem = serde_json::from_str(problem_json).map_err(err)?;
    let decision = py.detach(|| field_alloc::decide(&problem)).map_err(err)?;
    serde_json::to_string(&decision).map_err(err)
}

/// A synthetic field's problem as JSON (field_alloc::synthetic, seeded).
#[pyfunction]
#[pyo3(signature = (wells, plants, seed, compressor_share = 0.0, shut_in_share = 0.0))]
fn synthetic_field(
    wells: usize,
    plants: usize,
    seed: u64,
    compressor_share: f64,
    shut_in_share: f64,
) -> PyResult<String> {
    let spec = field_alloc::synthetic::Spec {
        wells,
        plants,
        compressor_share,
        shut_in_share,
        seed,
    };
    serde_json::to_string(&field_alloc::synthetic::field(&spec)).map_err(err)
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("NativeError", m.py().get_type::<NativeError>())?;
    m.add("PushRejected", m.py().get_type::<PushRejected>())?;
    m.add_function(wrap_pyfunction!(push_posterior, m)?)?;
    m.add_function(wrap_pyfunction!(simulate_batch, m)?)?;
    m.add_function(wrap_pyfunction!(simulate_inputs, m)?)?;
    m.add_function(wrap_pyfunction!(normalize_physics, m)?)?;
    m.add_function(wrap_pyfunction!(interval_score, m)?)?;
    m.add_function(wrap_pyfunction!(allocate_field, m)?)?;
    m.add_function(wrap_pyfunction!(synthetic_field, m)?)?;
    m.add_class::<PyPosterior>()?;
    Ok(())
}
