//! Lift-gas allocation for a field of any number of wells: pure computation, no bus, no I/O.
//!
//! A field is wells on plants (each plant's wells share one lift-gas limit) and compressors
//! (a limit shared by several plants). Each well has a tabulated performance curve (steady
//! liquid flow against gas), a value per L/min, bounds, and a status (open, locked, shut in
//! by the operator; or the optimiser may shut it in).
//!
//! - [`equal_slope`]: the exact optimum for concave curves, O(S log S) in the curves'
//!   segments (the KKT equal-slope solution, by handing out the gas in order of marginal
//!   value).
//! - [`shut_in`]: when wells may be shut in, a search over on/off with the exact allocation
//!   inside and a Lagrangian upper bound.
//! - [`decision`]: ranked moves, the active limits and their shadow prices.
//!
//! scripts/bench_field_alloc.py times these against scipy (SLSQP) and HiGHS (scipy's
//! linprog and milp) on the same problems at N = 3, 50 and 1,000 wells.

pub mod decision;
pub mod equal_slope;
pub mod problem;
pub mod shut_in;
pub mod synthetic;

pub use decision::{Decision, Method, decide};
pub use problem::{Compressor, Curve, Plant, Problem, ProblemError, Status, Well};
