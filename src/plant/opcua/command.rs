//! The command path of the live source: what the operator's mode lets through of the
//! optimiser's setpoints on `plant/cmd`. `advise` (the default) writes nothing; `auto` writes a
//! setpoint that the tag map names, within its bounds, at most once per `--write-interval`
//! for each setpoint; `confirm` holds each such move ([`Held`]) until an operator approves it
//! on `plant/approval`, and lets it expire otherwise. The write itself, with its read-back, is
//! `client::write_checked`; everything here is decided before any byte goes to the plant, and
//! is tested on its own.

use std::collections::BTreeMap;

use bus::msg::{CmdAction, PlantCmd};

use crate::shared::table::TagMap;

/// The operator's choice of what reaches the plant.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Mode {
    /// Nothing is written: decisions stay on `twin/decision` and the dashboard.
    Advise,
    /// Each move waits for an operator's approval on `plant/approval` (the dashboard, or
    /// `plant approve ID`), and expires unwritten after `--confirm-expiry`; an approved move is
    /// checked again as in `auto` and written.
    Confirm,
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

/// The setpoint a command moves, by its CONTRACTS.md name, and the value asked for in the
/// unit that name says (`None` for a valve or disturbance command).
pub fn setpoint_of(cmd: &PlantCmd) -> Option<(String, f64)> {
    match &cmd.action {
        CmdAction::GasLift { well, q_g_slpm } => Some((format!("well{well}.q_g_slpm"), *q_g_slpm)),
        CmdAction::PumpPressure { p_pump_bar } => Some(("p_pump_bar".to_string(), *p_pump_bar)),
        _ => None,
    }
}

/// A move held for an operator's approval (`confirm` mode).
#[derive(Debug, Clone, PartialEq)]
pub struct Held {
    /// The command as it came.
    pub cmd: PlantCmd,
    /// The setpoint it moves.
    pub setpoint: String,
    /// The value asked for, in the unit the setpoint's name says.
    pub value: f64,
    /// When it expires unwritten [wall s].
    pub expires_at_s: f64,
    announced_at_s: f64,
}

/// How a held move ended without being written.
#[derive(Debug, Clone, PartialEq)]
pub struct Dropped {
    /// The command's id.
    pub id: String,
    /// Why, for `plant/status`.
    pub reason: String,
}

/// The moves waiting for an operator, at most one per setpoint (a newer move of the same
/// setpoint supersedes the older: the operator approves what the optimiser wants now).
#[derive(Debug)]
pub struct Pending {
    expiry_s: f64,
    moves: BTreeMap<String, Held>,
}

/// A held move is announced again this often, so that a dashboard that joins late shows it.
pub const ANNOUNCE_EVERY_S: f64 = 5.0;

impl Pending {
    /// Moves expire `expiry_s` seconds after they arrive.
    pub fn new(expiry_s: f64) -> Self {
        Self {
            expiry_s,
            moves: BTreeMap::new(),
        }
    }

    /// Hold `cmd` (its gate check passed) from `now_s`; what it superseded.
    pub fn hold(&mut self, cmd: PlantCmd, now_s: f64) -> Vec<Dropped> {
        let Some((setpoint, value)) = setpoint_of(&cmd) else {
            return Vec::new();
        };
        let older: Vec<String> = self
            .moves
            .iter()
            .filter(|(_, h)| h.setpoint == setpoint)
            .map(|(id, _)| id.clone())
            .collect();
        let dropped = older
            .into_iter()
            .map(|id| {
                self.moves.remove(&id);
                Dropped {
                    reason: format!(
                        "superseded by {} ({setpoint} = {value}) before an operator approved it",
                        cmd.id
                    ),
                    id,
                }
            })
            .collect();
        self.moves.insert(
            cmd.id.clone(),
            Held {
                setpoint,
                value,
                expires_at_s: now_s + self.expiry_s,
                announced_at_s: f64::NEG_INFINITY,
                cmd,
            },
        );
        dropped
    }

    /// Take the move an approval names (`None` when nothing with that id waits: unknown,
    /// answered or expired already).
    pub fn take(&mut self, id: &str) -> Option<Held> {
        self.moves.remove(id)
    }

    /// The moves whose time ran out at `now_s`, removed.
    pub fn expire(&mut self, now_s: f64) -> Vec<Dropped> {
        let gone: Vec<String> = self
            .moves
            .iter()
            .filter(|(_, h)| now_s >= h.expires_at_s)
            .map(|(id, _)| id.clone())
            .collect();
        gone.into_iter()
            .map(|id| {
                self.moves.remove(&id);
                Dropped {
                    reason: format!(
                        "expired: no operator approved it within {} s (confirm mode); nothing was written",
                        self.expiry_s
                    ),
                    id,
                }
            })
            .collect()
    }

    /// The moves to announce at `now_s` (new ones, and each again every
    /// [`ANNOUNCE_EVERY_S`]), marked as announced.
    pub fn due(&mut self, now_s: f64) -> Vec<Held> {
        self.moves
            .values_mut()
            .filter(|h| now_s - h.announced_at_s >= ANNOUNCE_EVERY_S)
            .map(|h| {
                h.announced_at_s = now_s;
                h.clone()
            })
            .collect()
    }

    /// How many wait.
    pub fn len(&self) -> usize {
        self.moves.len()
    }

    /// Whether none waits.
    pub fn is_empty(&self) -> bool {
        self.moves.is_empty()
    }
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
        let (name, v_bus) = setpoint_of(cmd).ok_or_else(|| {
            "a live plant's valves and disturbances are not the twin's to move: \
             only gas-lift and pump setpoints are written"
                .to_string()
        })?;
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

    /// The operator's mode.
    pub fn mode(&self) -> Mode {
        self.mode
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

    fn gas(id: &str, q: f64) -> PlantCmd {
        PlantCmd {
            id: id.into(),
            ..cmd(CmdAction::GasLift {
                well: 1,
                q_g_slpm: q,
            })
        }
    }

    #[test]
    fn confirm_holds_one_move_per_setpoint_until_approved_and_expires_the_rest() {
        let mut p = Pending::new(60.0);
        assert!(p.hold(gas("a", 2.0), 0.0).is_empty());
        let pump = PlantCmd {
            id: "p".into(),
            ..cmd(CmdAction::PumpPressure { p_pump_bar: 1.3 })
        };
        assert!(p.hold(pump, 1.0).is_empty());
        // Both are announced at once, and again only after ANNOUNCE_EVERY_S.
        let due: Vec<String> = p.due(1.0).into_iter().map(|h| h.cmd.id).collect();
        assert_eq!(due, ["a", "p"]);
        assert!(p.due(1.0 + ANNOUNCE_EVERY_S - 0.1).is_empty());
        assert_eq!(p.due(1.0 + ANNOUNCE_EVERY_S).len(), 2);
        // A newer move of the same setpoint supersedes the older one.
        let d = p.hold(gas("b", 2.5), 10.0);
        assert_eq!(d.len(), 1);
        assert_eq!(d[0].id, "a");
        assert!(d[0].reason.contains("superseded by b"), "{}", d[0].reason);
        assert_eq!(p.len(), 2);
        assert!(
            p.take("a").is_none(),
            "a superseded move cannot be approved"
        );
        // The pump move expires 60 s after it came; b, later, still waits.
        let e = p.expire(61.0);
        assert_eq!(e.len(), 1);
        assert_eq!(e[0].id, "p");
        assert!(e[0].reason.contains("within 60 s"), "{}", e[0].reason);
        let h = p.take("b").expect("b waits");
        assert_eq!((h.setpoint.as_str(), h.value), ("well1.q_g_slpm", 2.5));
        assert!(p.is_empty() && p.expire(1e9).is_empty());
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
