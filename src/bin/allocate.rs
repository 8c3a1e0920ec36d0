//! `allocate FIELD.toml`: the lift-gas allocation of a field from its problem file (the
//! field_alloc crate; docs/FIELD_ALLOCATION.md): the ranked moves, the limits that bind and
//! what each costs. `--json` prints the whole decision; `--synthetic N` writes a seeded
//! synthetic field's problem file instead, to start from or to benchmark with.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;
use field_alloc::{Decision, Method, Problem, ProblemError, synthetic};
use gaslift_twin::shared::common::report_error;
use gaslift_twin::shared::toml_file::{self, FieldError};

#[derive(Debug, Parser)]
#[command(about = "Lift-gas allocation of a field of wells (docs/FIELD_ALLOCATION.md)")]
struct Args {
    /// The field's problem file (TOML, or JSON when it ends in .json).
    #[arg(required_unless_present = "synthetic")]
    field: Option<PathBuf>,
    /// Print the whole decision as JSON (schema-versioned) instead of the operator's view.
    #[arg(long)]
    json: bool,
    /// Moves to print (the largest first).
    #[arg(long, default_value_t = 10)]
    moves: usize,
    /// Write a synthetic field of this many wells as TOML to stdout instead.
    #[arg(long, value_name = "N")]
    synthetic: Option<usize>,
    /// Plants of the synthetic field.
    #[arg(long, default_value_t = 1)]
    plants: usize,
    /// Pairs of the synthetic field's plants share a compressor with this share of their
    /// two limits (0: none).
    #[arg(long, default_value_t = 0.0)]
    compressor_share: f64,
    /// Share of the synthetic field's wells that the optimiser may shut in.
    #[arg(long, default_value_t = 0.0)]
    shut_in_share: f64,
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

fn load(path: &PathBuf) -> anyhow::Result<Problem> {
    if path.extension().is_some_and(|e| e == "json") {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("field problem {}: cannot read it", path.display()))?;
        let problem: Problem = serde_json::from_str(&text)
            .with_context(|| format!("field problem {}", path.display()))?;
        problem
            .validate()
            .with_context(|| format!("field problem {}", path.display()))?;
        return Ok(problem);
    }
    Ok(toml_file::load_checked(
        path,
        "field problem",
        |p: &Problem| p.validate().map_err(as_field_error),
    )?)
}

/// A problem's own error as the loader's: a field error keeps its field, the others (an
/// infeasible limit, a curve that is not concave) are about the problem as a whole.
fn as_field_error(e: ProblemError) -> FieldError {
    match e {
        ProblemError::Field { field, problem } => FieldError::new(field, problem),
        other => FieldError::new("(the problem)", other.to_string()),
    }
}

fn print(d: &Decision, moves: usize) {
    let method = match d.method {
        Method::EqualSlope => "exact (equal slope)",
        Method::ShutInSearch => "shut-in search",
    };
    println!(
        "{method}: objective {:.4} (now {:.4}, {:+.4}); no allocation does better than {:.4}; \
         solved in {:.3} ms",
        d.objective,
        d.current_objective,
        d.objective - d.current_objective,
        d.upper_bound,
        d.solve_ms
    );
    println!("\nmoves ({} in all, the largest first):", d.moves.len());
    for m in d.moves.iter().take(moves) {
        println!("  {}   (value {:+.4})", m.text, m.expected_delta_value);
    }
    println!("\nlimits that bind (what one sL/min more brings / less costs):");
    if d.active.is_empty() {
        println!("  none");
    }
    for a in &d.active {
        println!(
            "  {:<22} {:<10} at {:>9.3} sL/min: {:+.4} / {:+.4} per sL/min",
            a.kind, a.name, a.limit_slpm, a.shadow_price_per_slpm, a.shadow_price_down_per_slpm
        );
    }
}

fn main() -> ExitCode {
    let args = Args::parse();
    let run = || -> anyhow::Result<()> {
        if let Some(wells) = args.synthetic {
            let spec = synthetic::Spec {
                wells,
                plants: args.plants,
                compressor_share: args.compressor_share,
                shut_in_share: args.shut_in_share,
                seed: args.seed,
            };
            print!("{}", toml::to_string(&synthetic::field(&spec))?);
            return Ok(());
        }
        let path = args.field.as_ref().expect("clap requires it");
        let problem = load(path)?;
        let decision = field_alloc::decide(&problem)
            .with_context(|| format!("allocating {}", path.display()))?;
        if args.json {
            println!("{}", serde_json::to_string_pretty(&decision)?);
        } else {
            print(&decision, args.moves);
        }
        Ok(())
    };
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => report_error(&e),
    }
}
