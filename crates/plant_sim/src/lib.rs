//! plant_sim: the virtual three-well gas-lift rig of `../shared/PLANT_MODEL.md`.
//!
//! Pure computation, no IO beyond reading its own TOML files.
//!
//! - [`PlantParams`]: the model's parameters (rig values by default; every field
//!   overridable from TOML, [`PlantParams::from_file`]), [`GasConversion`] picks the source's
//!   injection conversion (default) or the standard-density one.
//! - [`PhysicsFile`]: the parameters the twin's side believes (nominal or fitted by
//!   `calibrate`), with their reference openings and sensor noise.
//! - [`Inputs`]: Q_g,i in **sL/min** (the flow controllers' unit), P_pump in **Pa** absolute,
//!   v_o,i in 0..1; constant over one sample interval.
//! - [`Plant`]: per well the semi-explicit index-1 DAE in `(m_g, m_l | P_bi, q_l, P_rh, q_t)`
//!   integrated by fixed-step Radau IIA (order 5, L-stable, `radau`), built at the steady
//!   state of given inputs; [`Plant::step`] advances one sample, [`Plant::well`] gives the
//!   holdups and every algebraic variable. Newton failure is [`SimError::NewtonDiverged`].
//! - [`Scenario`] (TOML files in `scenarios/`, schema in `docs/SCENARIOS.md`) and
//!   [`ScenarioRun`], which yields [`Sample`]s one by one and takes operator [`Command`]s.
//! - [`simulate_batch`]: many [`Experiment`]s of piecewise-constant inputs in parallel into a
//!   column-major [`Dataset`]; [`lhs_design`] / [`doe_experiments`] build the paper's DoE.
//!
//! Sample timing follows `docs/CONTRACTS.md`: sample k holds the state at t_k and the
//! inputs applied over [t_k, t_k+1). Algebraic readings (Q_l, P_rh) at t_k are the left
//! limit, computed with the inputs of the interval that ended at t_k, so a reading at k
//! depends on inputs at lags >= 1 only.
//!
//! ```
//! use plant_sim::{Inputs, IntegratorOptions, Plant, PlantParams};
//! let mut plant =
//!     Plant::at_steady_state(PlantParams::default(), Inputs::rig(), 1.0, IntegratorOptions::default())?;
//! let mut u = Inputs::rig();
//! u.q_g_slpm[0] = 4.0;
//! for _ in 0..30 {
//!     plant.step(&u)?;
//! }
//! let q_l_lpm = plant.well(0).alg.w_l / plant.params().rho_l_kg_m3 * 60_000.0;
//! assert!(q_l_lpm > 7.81); // more lift gas, more liquid
//! # Ok::<(), plant_sim::SimError>(())
//! ```
pub mod batch;
pub mod error;
pub mod faults;
pub mod mismatch;
pub mod model;
pub mod params;
pub mod physics;
pub mod plant;
pub mod radau;
pub mod scenario;
pub mod sensors;

pub use batch::{
    BatchOptions, Dataset, DoeBounds, Experiment, Segment, doe_experiments, latin_hypercube,
    lhs_design, simulate_batch,
};
pub use error::{InputError, ScenarioError, SimError};
pub use faults::{FaultKind, FaultSpec, Sensor};
pub use mismatch::Mismatch;
pub use model::{Algebraic, HoldupOde, Inputs, Limits, N_WELLS, WellInputs};
pub use params::{GasConversion, PlantParams, WellParams};
pub use physics::{ModelResidual, PhysicsFile};
pub use plant::{Formulation, IntegratorOptions, Plant, WellState};
pub use radau::{NewtonOptions, SolverStats};
pub use scenario::{
    Command, Event, EventKind, OperatingPoint, RunOptions, Scenario, ScenarioRun, Target,
    TrackerConfig,
};
pub use sensors::{GasLoopConfig, NoiseLevels, Sample, WellSample, sample_columns};
