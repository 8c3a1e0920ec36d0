//! The command path of the live source: what the operator's mode lets through of the
//! optimiser's setpoints on `plant/cmd`. `advise` (the default) writes nothing; `auto` writes a
//! setpoint that the tag map names, within its bounds, at most once per `--write-interval`
//! for each setpoint. The write itself, with its read-back, is `client::write_checked`;
//! everything here is decided before any byte goes to the plant, and is tested on its own.

use std::collections::BTreeMap;

use bus::msg::{CmdAction, PlantCmd};

use crate::shared::table::TagMap;

/// The operator's choice of what reaches the plant.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Mode {
    /// Nothing is written: decisions stay on `twin/decision` and the dashboard.
    Advise,
    /// Setpoints within the tag map's bounds are written, rate-limited, and read back.
    Auto,
}

/// A write the mode lets through.
#[derive(Debug, Clone, PartialEq)]
pub struct Write {
    /// The setpoint, by its CONTRACTS.md name.
    pub name: String,
    /// Its NodeId, as the tag map writes it.
    pub node: String,
    /// The value in the setpoint's own unit.
    pub value: f64,
}

/// The gate between `plant/cmd` and the plant.
#[derive(Debug)]
pub struct Gate {
    mode: Mode,
    write_interval_s: f64,
    last_write: BTreeMap<String, f64>,
}

impl Gate {
    /// A gate in `mode`, one write per setpoint per `write_interval_s` seconds at most.
    pub fn new(mode: Mode, write_interval_s: f64) -> Self {
        Self {
            mode,
            write_interval_s,
            last_write: BTreeMap::new(),
        }
    }

    /// What to write for `cmd` at wall time `now_s`, or why nothing is.
    pub fn check(&self, cmd: &PlantCmd, tags: &TagMap, now_s: f64) -> Result<Write, String> {
        if self.mode == Mode::Advise {
            return Err(
                "the OPC UA source runs in advise mode: it writes nothing to the plant \
                        (--commands auto writes setpoints within the tag map's bounds)"
                    .into(),
            );
        }
        let (name, v_bus) = match &cmd.action {
            CmdAction::GasLift { well, q_g_slpm } => (format!("well{well}.q_g_slpm"), *q_g_slpm),
            CmdAction::PumpPressure { p_pump_bar } => ("p_pump_bar".to_string(), *p_pump_bar),
            _ => {
                return Err(
                    "a live plant's valves and disturbances are not the twin's to move: \
                            only gas-lift and pump setpoints are written"
                        .into(),
                );
            }
        };
        let spec = tags.setpoints.get(&name).ok_or_else(|| {
            format!("the tag map has no [setpoints] entry for {name}: nothing to write it to")
        })?;
        let value = spec.from_bus(v_bus, tags.table.p_atm_bar);
        if !(value.is_finite() && (spec.min..=spec.max).contains(&value)) {
            return Err(format!(
                "{name} = {value} {:?} is outside the tag map's bounds {}..{}",
                spec.unit, spec.min, spec.max
            ));
        }
        if let Some(last) = self.last_write.get(&name)
            && now_s - last < self.write_interval_s
        {
            return Err(format!(
                "{name} was written {:.1} s ago; at most one write per {} s (--write-interval)",
                now_s - last,
                self.write_interval_s
            ));
        }
        Ok(Write {
            name,
            node: spec.node.clone(),
            value,
        })
    }

    /// A write went out at `now_s` (whatever its result: a refused one counts too, so that a
    /// refusing server is not hammered).
    pub fn wrote(&mut self, name: &str, now_s: f64) {
        self.last_write.insert(name.to_string(), now_s);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bus::msg::BusMessage;

    fn tags() -> TagMap {
        toml::from_str(
            r#"
schema_version = 1
[table]
time_column = "t"
dt_s = 1.0
[signals]
p_pump_bar = { node = "ns=2;s=PI-104", unit = "bar_g" }
"well1.q_g_slpm" = { node = "ns=2;s=FIC-104", unit = "sl_min" }
"well1.q_l_lpm" = { node = "ns=2;s=FI-101", unit = "l_min" }
"well1.p_rh_bar" = { node = "ns=2;s=PI-101", unit = "mbar_g" }
[setpoints]
"well1.q_g_slpm" = { node = "ns=2;s=FIC-104.SP", unit = "sl_min", min = 0.5, max = 5.0 }
p_pump_bar = { node = "ns=2;s=PI-104.SP", unit = "bar_g", min = 0.1, max = 0.5 }
"#,
        )
        .unwrap()
    }

    fn cmd(action: CmdAction) -> PlantCmd {
        PlantCmd {
            schema_version: PlantCmd::SCHEMA_VERSION,
            id: "c".into(),
            action,
        }
    }

    #[test]
    fn advise_writes_nothing() {
        let g = Gate::new(Mode::Advise, 5.0);
        let e = g
            .check(
                &cmd(CmdAction::GasLift {
                    well: 1,
                    q_g_slpm: 2.0,
                }),
                &tags(),
                0.0,
            )
            .unwrap_err();
        assert!(e.contains("advise mode"), "{e}");
    }

    #[test]
    fn auto_writes_within_bounds_in_the_setpoints_unit_and_rate_limits() {
        let t = tags();
        let mut g = Gate::new(Mode::Auto, 5.0);
        let w = g
            .check(
                &cmd(CmdAction::GasLift {
                    well: 1,
                    q_g_slpm: 2.0,
                }),
                &t,
                0.0,
            )
            .unwrap();
        assert_eq!((w.node.as_str(), w.value), ("ns=2;s=FIC-104.SP", 2.0));
        // The pump setpoint is in bar g: 1.31325 bar a is 0.3 bar g.
        let w = g
            .check(
                &cmd(CmdAction::PumpPressure {
                    p_pump_bar: 1.31325,
                }),
                &t,
                0.0,
            )
            .unwrap();
        assert!((w.value - 0.3).abs() < 1e-12, "{}", w.value);
        let e = g
            .check(
                &cmd(CmdAction::GasLift {
                    well: 1,
                    q_g_slpm: 9.0,
                }),
                &t,
                0.0,
            )
            .unwrap_err();
        assert!(e.contains("outside the tag map's bounds 0.5..5"), "{e}");
        let e = g
            .check(
                &cmd(CmdAction::GasLift {
                    well: 2,
                    q_g_slpm: 1.0,
                }),
                &t,
                0.0,
            )
            .unwrap_err();
        assert!(e.contains("no [setpoints] entry for well2.q_g_slpm"), "{e}");
        g.wrote("well1.q_g_slpm", 10.0);
        let e = g
            .check(
                &cmd(CmdAction::GasLift {
                    well: 1,
                    q_g_slpm: 2.5,
                }),
                &t,
                12.0,
            )
            .unwrap_err();
        assert!(e.contains("at most one write per 5 s"), "{e}");
        assert!(
            g.check(
                &cmd(CmdAction::GasLift {
                    well: 1,
                    q_g_slpm: 2.5
                }),
                &t,
                15.0
            )
            .is_ok()
        );
        let e = g
            .check(&cmd(CmdAction::Valve { well: 1, v_o: 0.5 }), &t, 20.0)
            .unwrap_err();
        assert!(e.contains("not the twin's to move"), "{e}");
    }
}
