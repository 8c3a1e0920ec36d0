//! `offline_train._native`: the Rust side of the offline trainer.
//!
//! Thin glue, numpy in and out, the GIL released (`Python::detach`) around all Rust work:
//!
//! - [`simulate_batch`]: the plant (crates/plant_sim) over many piecewise-constant
//!   experiments in parallel, into contiguous `[N, T]` / `[N, T, 3]` arrays.
//! - [`PyPosterior`] (`Posterior` in Python): twin_core's posterior loader and batched
//!   ensemble evaluator, for parity tests against torch and offline analysis.
//!
//! Every error from Rust is raised as `offline_train._native.NativeError` carrying the Rust
//! error's message (it names the field, tensor or experiment and the problem).

use std::path::PathBuf;

use numpy::ndarray::{Array2, Array3};
use numpy::{IntoPyArray, PyArray2, PyReadonlyArray1, PyReadonlyArray2};
use plant_sim::{Inputs, IntegratorOptions, N_WELLS, Plant, PlantParams};
use pyo3::create_exception;
use pyo3::exceptions::PyException;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use rayon::prelude::*;

create_exception!(
    _native,
    NativeError,
    PyException,
    "An error reported by the Rust side (plant simulation or posterior)."
);

fn err(e: impl std::fmt::Display) -> PyErr {
    NativeError::new_err(e.to_string())
}

/// Per-experiment simulated series, row-major `[T]` or `[T, 3]`.
#[derive(Debug, Default)]
struct ExpOut {
    m_g: Vec<f64>,
    m_l: Vec<f64>,
    p_rh_bar: Vec<f64>,
    q_l_lpm: Vec<f64>,
}

/// One experiment: the plant starts at the steady state of `prev` (the previous design point,
/// so each experiment opens with the step response from it) and holds `u` for `n` samples.
/// Sample k records the state at t_k and the inputs applied over [t_k, t_k+1) (CONTRACTS.md).
fn run_experiment(
    params: &PlantParams,
    prev: Inputs,
    u: Inputs,
    n: usize,
    dt_s: f64,
    opts: IntegratorOptions,
) -> Result<ExpOut, plant_sim::SimError> {
    let mut plant = Plant::at_steady_state(params.clone(), prev, dt_s, opts)?;
    let mut out = ExpOut {
        m_g: Vec::with_capacity(n * N_WELLS),
        m_l: Vec::with_capacity(n * N_WELLS),
        p_rh_bar: Vec::with_capacity(n * N_WELLS),
        q_l_lpm: Vec::with_capacity(n * N_WELLS),
    };
    for k in 0..n {
        for i in 0..N_WELLS {
            let w = plant.well(i);
            out.m_g.push(w.m_g);
            out.m_l.push(w.m_l);
            out.p_rh_bar.push(w.alg.p_rh / 1e5);
            // w_l [kg/s] -> L/min through the liquid density.
            out.q_l_lpm.push(w.alg.w_l / params.rho_l_kg_m3 * 60_000.0);
        }
        if k + 1 < n {
            plant.step(&u)?;
        }
    }
    Ok(out)
}

fn inputs_of(q: &[f64], p_bar: f64, v: &[f64]) -> Inputs {
    Inputs {
        q_g_slpm: [q[0], q[1], q[2]],
        p_pump_pa: p_bar * 1e5,
        v_o: [v[0], v[1], v[2]],
    }
}

/// Simulate N experiments of piecewise-constant inputs.
///
/// `q_g_slpm [N, 3]` (sL/min), `p_pump_bar [N]` (bar a), `v_o [N, 3]` (0..1): the inputs of
/// each experiment, held for `n_samples` samples of `dt_s`.  Experiment j starts at the steady
/// state of experiment j-1's inputs (j = 0: of `start_*`, by default the rig's operating
/// point), so the batch is the paper's chained design and still parallel over experiments.
/// Returns a dict of float64 arrays `[N, T, 3]`: `m_g_kg`, `m_l_kg`, `p_rh_bar`, `q_l_lpm`.
#[pyfunction]
#[pyo3(signature = (q_g_slpm, p_pump_bar, v_o, n_samples, dt_s=1.0, substeps=1, start_q_g_slpm=None, start_p_pump_bar=None))]
#[allow(clippy::too_many_arguments)]
fn simulate_batch<'py>(
    py: Python<'py>,
    q_g_slpm: PyReadonlyArray2<'py, f64>,
    p_pump_bar: PyReadonlyArray1<'py, f64>,
    v_o: PyReadonlyArray2<'py, f64>,
    n_samples: usize,
    dt_s: f64,
    substeps: u32,
    start_q_g_slpm: Option<[f64; 3]>,
    start_p_pump_bar: Option<f64>,
) -> PyResult<Bound<'py, PyDict>> {
    let q = q_g_slpm.as_array();
    let p = p_pump_bar.as_array();
    let v = v_o.as_array();
    let n = p.len();
    if q.shape() != [n, N_WELLS] {
        return Err(err(format!("q_g_slpm: expected shape [{n}, 3], found {:?}", q.shape())));
    }
    if v.shape() != [n, N_WELLS] {
        return Err(err(format!("v_o: expected shape [{n}, 3], found {:?}", v.shape())));
    }
    if n_samples == 0 {
        return Err(err("n_samples must be >= 1"));
    }
    let design: Vec<Inputs> = (0..n)
        .map(|j| {
            let qj: Vec<f64> = q.row(j).to_vec();
            let vj: Vec<f64> = v.row(j).to_vec();
            inputs_of(&qj, p[j], &vj)
        })
        .collect();
    for (j, u) in design.iter().enumerate() {
        let bad = u.q_g_slpm.iter().chain(u.v_o.iter()).chain([u.p_pump_pa].iter()).any(|x| !x.is_finite());
        if bad {
            return Err(err(format!("experiment {j}: non-finite input")));
        }
        if u.v_o.iter().any(|&x| !(0.0..=1.0).contains(&x)) {
            return Err(err(format!("experiment {j}: v_o {:?} outside [0, 1]", u.v_o)));
        }
        if u.q_g_slpm.iter().any(|&x| x < 0.0) || u.p_pump_pa <= 0.0 {
            return Err(err(format!("experiment {j}: negative gas flow or non-positive P_pump")));
        }
    }
    let start = {
        let mut s = Inputs::rig();
        if let Some(qs) = start_q_g_slpm {
            s.q_g_slpm = qs;
        }
        if let Some(pb) = start_p_pump_bar {
            s.p_pump_pa = pb * 1e5;
        }
        if let Some(first) = design.first() {
            s.v_o = first.v_o;
        }
        s
    };
    let params = PlantParams::default();
    let opts = IntegratorOptions {
        substeps,
        ..IntegratorOptions::default()
    };
    let results: Vec<Result<ExpOut, String>> = py.detach(|| {
        (0..n)
            .into_par_iter()
            .map(|j| {
                let prev = if j == 0 { start } else { design[j - 1] };
                run_experiment(&params, prev, design[j], n_samples, dt_s, opts)
                    .map_err(|e| format!("experiment {j}: {e}"))
            })
            .collect()
    });
    let mut m_g = Vec::with_capacity(n * n_samples * N_WELLS);
    let mut m_l = Vec::with_capacity(n * n_samples * N_WELLS);
    let mut p_rh = Vec::with_capacity(n * n_samples * N_WELLS);
    let mut q_l = Vec::with_capacity(n * n_samples * N_WELLS);
    for r in results {
        let e = r.map_err(err)?;
        m_g.extend(e.m_g);
        m_l.extend(e.m_l);
        p_rh.extend(e.p_rh_bar);
        q_l.extend(e.q_l_lpm);
    }
    let shape = (n, n_samples, N_WELLS);
    let d = PyDict::new(py);
    for (name, data) in [("m_g_kg", m_g), ("m_l_kg", m_l), ("p_rh_bar", p_rh), ("q_l_lpm", q_l)] {
        let arr = Array3::from_shape_vec(shape, data).map_err(err)?;
        d.set_item(name, arr.into_pyarray(py))?;
    }
    Ok(d)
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
        let inner = py.detach(|| twin_core::Posterior::<f64>::from_file(&path)).map_err(err)?;
        Ok(Self { inner })
    }

    /// Validate safetensors bytes.
    #[staticmethod]
    fn from_bytes(py: Python<'_>, data: &[u8]) -> PyResult<Self> {
        let inner = py.detach(|| twin_core::Posterior::<f64>::from_bytes(data)).map_err(err)?;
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
        self.inner.spec.networks.iter().map(|n| n.name.clone()).collect()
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
        let out = py.detach(|| twin_core::predict_batch(p, idx, &flat)).map_err(err)?;
        let arr = Array2::from_shape_vec((n, p.k), out).map_err(err)?;
        Ok(arr.into_pyarray(py))
    }
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("NativeError", m.py().get_type::<NativeError>())?;
    m.add_function(wrap_pyfunction!(simulate_batch, m)?)?;
    m.add_class::<PyPosterior>()?;
    Ok(())
}
