//! gaslift-twin: the binaries' library. Each binary in `src/bin` is a thin `main` over a
//! `run_*` function here, so tests drive the same code the users run.
