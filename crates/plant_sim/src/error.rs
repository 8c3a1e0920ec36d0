//! Error types of the crate.

use std::path::{Path, PathBuf};

/// A value outside its allowed range: from a scenario, an operator command or a batch design.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field} = {value}: {problem}")]
pub struct InputError {
    /// The input's name in the CONTRACTS.md namespace (`well2.v_o`, `p_pump_bar`, ...).
    pub field: String,
    /// The offending value, in the field's unit.
    pub value: f64,
    /// What is wrong, with the allowed range.
    pub problem: String,
}

/// Failures of the simulation itself.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SimError {
    /// Newton on the stage equations did not converge even after refreshing the Jacobian and
    /// halving the step `max_halvings` times. `residual` is the max-norm of the scaled
    /// residual (differential rows in units of the state scale per second, algebraic rows
    /// relative to their typical magnitude) at the last iterate.
    #[error(
        "Newton iteration diverged in well {well} at t = {t} s (scaled residual {residual:.3e}); \
         the inputs may be outside the model's envelope"
    )]
    NewtonDiverged {
        /// Start time of the failing step [s].
        t: f64,
        /// 1-based well number.
        well: usize,
        /// Scaled residual max-norm at the last iterate.
        residual: f64,
    },
    /// No steady state exists (or none was found) for the given inputs.
    #[error("no steady state for well {well}: {problem}")]
    NoSteadyState {
        /// 1-based well number.
        well: usize,
        /// Why.
        problem: String,
    },
    /// An input or command value is out of range.
    #[error("invalid input: {0}")]
    InvalidInput(#[from] InputError),
    /// A simulator setting is unusable.
    #[error("invalid setting `{field}`: {problem}")]
    InvalidConfig {
        /// The setting.
        field: String,
        /// What is wrong.
        problem: String,
    },
    /// An experiment of a batch failed.
    #[error("experiment {index}: {source}")]
    InExperiment {
        /// 0-based index of the experiment.
        index: usize,
        /// The failure.
        #[source]
        source: Box<SimError>,
    },
}

/// Problems with a scenario or parameter file. Every variant says which file (when the text
/// came from one), and which field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ScenarioError {
    /// The file could not be read.
    #[error("{}: cannot read: {message}", file.display())]
    Io {
        /// The file.
        file: PathBuf,
        /// The OS error.
        message: String,
    },
    /// TOML syntax error, unknown field, missing field or wrong type; the message from the
    /// TOML parser names the field and the line.
    #[error("{}: {message}", display_file(file))]
    Parse {
        /// The file, if the text came from one.
        file: Option<PathBuf>,
        /// The parser's message.
        message: String,
    },
    /// A field parsed but its value is not allowed.
    #[error("{}: field `{field}`: {problem}", display_file(file))]
    Invalid {
        /// The file, if the text came from one.
        file: Option<PathBuf>,
        /// Dotted path of the field, e.g. `events[1].duration_s`.
        field: String,
        /// What is wrong, with the allowed range.
        problem: String,
    },
}

fn display_file(file: &Option<PathBuf>) -> String {
    match file {
        Some(f) => f.display().to_string(),
        None => "<scenario text>".to_string(),
    }
}

impl ScenarioError {
    /// Attach the file the text came from.
    pub fn with_file(self, path: &Path) -> Self {
        match self {
            ScenarioError::Parse { message, .. } => ScenarioError::Parse {
                file: Some(path.to_path_buf()),
                message,
            },
            ScenarioError::Invalid { field, problem, .. } => ScenarioError::Invalid {
                file: Some(path.to_path_buf()),
                field,
                problem,
            },
            e @ ScenarioError::Io { .. } => e,
        }
    }
}

/// Parse TOML text into `T` and validate it; errors name the field (not yet the file).
pub(crate) fn parse_validated<T: serde::de::DeserializeOwned>(
    text: &str,
    validate: impl FnOnce(&T) -> Result<(), (String, String)>,
) -> Result<T, ScenarioError> {
    let v: T = toml::from_str(text).map_err(|e| ScenarioError::Parse {
        file: None,
        message: e.to_string(),
    })?;
    validate(&v).map_err(|(field, problem)| ScenarioError::Invalid {
        file: None,
        field,
        problem,
    })?;
    Ok(v)
}

/// Read a TOML file and parse it with `parse`; errors name the file.
pub(crate) fn read_toml_file<T>(
    path: &Path,
    parse: impl FnOnce(&str) -> Result<T, ScenarioError>,
) -> Result<T, ScenarioError> {
    let text = std::fs::read_to_string(path).map_err(|e| ScenarioError::Io {
        file: path.to_path_buf(),
        message: e.to_string(),
    })?;
    parse(&text).map_err(|e| e.with_file(path))
}
