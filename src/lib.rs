//! gaslift-twin: the binaries' library. Each binary in `src/bin` is a thin `main` over a
//! `run_*` function here, so tests drive the same code the users run.
//!
//! # Layout
//!
//! One folder per binary, a neutral home for what several of them share, and the scoring code
//! apart. A binary's folder uses `shared/`, `detect/` and the crates, never another binary's
//! folder; only the scenario runner, which starts them all, and `scoring/` reach across.
//!
//! | folder | makes | holds |
//! |---|---|---|
//! | `plant/` | `plant` | `daemon.rs` (a scenario on the bus), `source.rs` (`plant source`: a recorded table in the plant's place), `opcua/` (`plant source opc.tcp://...`: a live plant over OPC UA; `client.rs` the session, `align.rs` the sample clock), `outlet.rs` (the bus side both sources share), `simulate.rs` (`plant simulate`), `link.rs` (the run id, status and the twin's acknowledgement that both publishers use) |
//! | `twin/` | `twin` | `daemon.rs` (the posterior ensemble on the bus, the hot swap), `cognition.rs` (the cognitive crate wired to bus messages) |
//! | `optimize/` | `optimize` | `daemon.rs` (the decision loop on the bus), `seen.rs` (the measured plant as the optimiser keeps it); the allocation itself is the `ensemble_alloc` crate |
//! | `dash/` | `dash` | the web dashboard: `mod.rs` (bus side), `window.rs` (what the page shows), `http.rs`, `assets.rs` |
//! | `record/`, `replay/` | `record`, `replay` | MCAP recording of the bus, and its replay |
//! | `secure/` | `secure`, `hub` | credentials, role configs and the mutual-TLS router |
//! | `scenario/` | `scenario` | `run.rs`: plant, twin, optimiser, trainer and recorder on a fresh bus, then the scorecards |
//! | `sensitivity/` | `sensitivity` | `mod.rs` (replay grid), `false_alarm*.rs` (`sensitivity batch`), `detector_streams.rs`, `sensor_record.rs` (`sensitivity sensor-check`) |
//! | (bin only) | `allocate` | field-scale allocation: the `field_alloc` crate |
//! | `shared/` | - | `common.rs` (bus flags, tracing, Ctrl-C, Python), `trust.rs` (posterior signatures), `table.rs` (recorded tables), `meas.rs` (a simulator sample as `plant/meas`), `posterior_header.rs` (a posterior's header without its weights), `toml_file.rs` (the one TOML loader and its error) |
//! | `detect/` | - | detection that the twin and the false-alarm analysis share: `sequential.rs`, `sensor_health.rs`, `targets.rs` (a prediction as the tracker reads it) |
//! | `scoring/` | - | the only code that may read the plant's hidden states and the scenario's schedule: `scenario_report.rs`, `record_report.rs`, `band_score.rs`, `optimum.rs`, `optimizer_score.rs`, `false_alarm_sensor.rs` |

pub mod dash;
pub mod detect;
pub mod optimize;
pub mod plant;
pub mod record;
pub mod replay;
pub mod scenario;
pub mod scoring;
pub mod secure;
pub mod sensitivity;
pub mod shared;
pub mod twin;
