//! The twin's sample clock over a live server's tags: readings arrive one tag at a time, each
//! stamped by its server, and leave as whole samples, one per sampling interval, each with the
//! flags a table's rows would get (missing, out of range, frozen, gap) and the ones only a live
//! source has (bad, uncertain, stale).
//!
//! The clock runs on the servers' source timestamps, not on arrival: a reading stamped `s`
//! belongs to slot `round((s - s0) / dt)`, `s0` the stamp of the first reading with a value.
//! Slot `n` is published as soon as every tag has a reading in it or after it (a tag's
//! readings come in stamp order, so one that has moved on has nothing more for `n`), or once
//! `lag_slots` sampling intervals of wall time have passed since anything for `n` (or after
//! it) arrived: a tag that late is published held. A slot nothing arrived for becomes known
//! when the newest slot seen, advanced by the wall time since it arrived, reaches it, so that
//! a plant whose values stop changing (a server reports only changes) still gets its samples.
//! A tag without a reading is read as unchanged until `stale_slots` have passed, then flagged
//! stale. Arrival order within a burst does not matter: a server that sends one tag's queue
//! before the next tag's (a fast replay) gives the same samples as one that sends scans.
//! While the link is down no sample is made; the first after it carries a gap, as a table row
//! after a hole does. Nothing here reads the bus or the network: it is tested on its own.

use std::collections::BTreeMap;

use bus::msg::{QualityFlag, QualityKind};

use crate::shared::table::{RecordSample, SignalQuality};

/// What the server said of a reading (OPC UA's status classes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Status {
    /// Good.
    Good,
    /// Uncertain: the value is published, not scored.
    Uncertain,
    /// Bad (or not a number): the last good value is held.
    Bad,
}

/// One reading of one tag.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reading {
    /// Which tag, in the tag map's published order.
    pub tag: usize,
    /// Its source timestamp [s since the Unix epoch].
    pub stamp_s: f64,
    /// The value in the tag's own unit; `None` when the server sent none.
    pub value: Option<f64>,
    /// Its status.
    pub status: Status,
}

/// What the aligner counted.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct AlignReport {
    /// Readings taken.
    pub readings: u64,
    /// Readings stamped in a slot already published (late past the lag): dropped.
    pub late: u64,
    /// Readings replaced by a later one of the same tag in the same slot.
    pub superseded: u64,
    /// Slots published without some tag's reading (held as unchanged, or stale).
    pub incomplete: u64,
    /// Slots skipped: nothing arrived for them (the link down, the server silent).
    pub skipped_slots: u64,
    /// Readings of a tag dropped before its first one with a value (the clock's origin is the
    /// first value of any tag).
    pub before_first_value: u64,
    /// Samples dropped at the start, before every tag had a good value.
    pub leading_dropped: u64,
    /// Samples published.
    pub samples: u64,
}

/// The sample clock.
#[derive(Debug)]
pub struct Aligner {
    dt: f64,
    lag_slots: i64,
    stale_slots: i64,
    quality: Vec<SignalQuality>,
    /// Per tag, its readings by slot, not yet published.
    pending: Vec<BTreeMap<i64, Reading>>,
    /// Per tag, the slot of its last reading and that reading's status.
    last: Vec<Option<(i64, Status)>>,
    /// Per tag, whether a reading with a value has arrived.
    has_had_value: Vec<bool>,
    s0: Option<f64>,
    next: i64,
    /// The newest slot seen, and the wall time [s] it arrived at.
    clock: Option<(i64, f64)>,
    /// The wall time [s] the first reading of each slot not yet published arrived at.
    first_seen: BTreeMap<i64, f64>,
    last_published: Option<i64>,
    outage: bool,
    fresh_since_up: bool,
    link_up: bool,
    /// The newest wall time [s] the server was heard from (a reading, or an answered publish
    /// request: a keep-alive when nothing changed).
    last_alive: f64,
    /// The counts.
    pub report: AlignReport,
}

impl Aligner {
    /// A clock of `dt` seconds over the tags' quality states (in published order).
    pub fn new(dt: f64, lag_slots: i64, stale_slots: i64, quality: Vec<SignalQuality>) -> Self {
        let n = quality.len();
        Self {
            dt,
            lag_slots: lag_slots.max(0),
            stale_slots: stale_slots.max(1),
            quality,
            pending: vec![BTreeMap::new(); n],
            last: vec![None; n],
            has_had_value: vec![false; n],
            s0: None,
            next: 0,
            clock: None,
            first_seen: BTreeMap::new(),
            last_published: None,
            outage: false,
            fresh_since_up: false,
            link_up: true,
            last_alive: f64::NEG_INFINITY,
            report: AlignReport::default(),
        }
    }

    /// A reading arrived at wall time `now_s`.
    pub fn push(&mut self, r: Reading, now_s: f64) {
        self.report.readings += 1;
        self.alive(now_s);
        if self.outage && self.link_up {
            self.fresh_since_up = true;
        }
        // The clock starts at the first reading with a value: a server's "no data yet" (the
        // Bad status of a tag that has never been written) is no time origin.
        // Likewise a tag's Bad readings before its first value: there is nothing to hold
        // yet, and a server's initial "waiting for data" must not stand in a slot that the
        // tag's first real reading is about to fill.
        let has_value = r.status != Status::Bad && r.value.is_some();
        if !has_value && !self.has_had_value[r.tag] {
            self.report.before_first_value += 1;
            return;
        }
        self.has_had_value[r.tag] |= has_value;
        let s0 = *self.s0.get_or_insert(r.stamp_s);
        let slot = ((r.stamp_s - s0) / self.dt).round() as i64;
        if slot < self.next {
            self.report.late += 1;
            return;
        }
        if self.pending[r.tag].insert(slot, r).is_some() {
            self.report.superseded += 1;
        }
        if self.clock.is_none_or(|(c, _)| slot >= c) {
            self.clock = Some((slot, now_s));
        }
        self.first_seen.entry(slot).or_insert(now_s);
    }

    /// The server was heard from at wall time `at_s` (an answered publish request). A slot
    /// nothing arrived for is published by the clock only once the server has been heard from
    /// after that slot's time: silence from a live server is a plant that did not change, and
    /// silence from a dead network (before the session notices it) is not, so its samples wait
    /// for what the network holds instead of being made from the last values.
    pub fn alive(&mut self, at_s: f64) {
        self.last_alive = self.last_alive.max(at_s);
    }

    /// The link to the server went down (`false`) or came back (`true`). While it is down the
    /// clock stands still and no sample is made for a slot nothing arrived for; once readings
    /// come again, the slots of the outage are skipped and the first sample after it carries a
    /// gap. Readings the server kept for the outage (a transferred subscription) fill their
    /// slots as usual: then nothing was lost and nothing is skipped.
    pub fn link(&mut self, up: bool, now_s: f64) {
        if !up && self.link_up {
            self.outage = true;
            self.fresh_since_up = false;
        }
        if up && !self.link_up {
            // The clock runs again from the newest stamp seen, not from the time it stopped.
            if let Some((c, _)) = self.clock {
                self.clock = Some((c, now_s));
            }
        }
        self.link_up = up;
    }

    /// The wall time slot `n` became known at: the first arrival for it or a later slot, or,
    /// past the newest slot seen, when the clock (running from that slot's arrival) reached
    /// it.
    /// Whether only the clock knows it (nothing arrived for it or after it).
    fn known_at(&self, n: i64) -> Option<(f64, bool)> {
        let seen = self.first_seen.range(n..).map(|(_, &t)| t).reduce(f64::min);
        let (c, at) = self.clock?;
        Some(match seen {
            Some(t) => (t, false),
            None => (at + (n - c) as f64 * self.dt, true),
        })
    }

    /// The next sample, if its slot is due at wall time `now_s`.
    pub fn pop(&mut self, now_s: f64) -> Option<RecordSample> {
        loop {
            self.clock?;
            let n = self.next;
            // Every tag has a reading in slot n or after it: nothing more will come for n.
            let settled = self.pending.iter().all(|p| !p.is_empty());
            if settled && !self.pending.iter().any(|p| p.contains_key(&n)) {
                // Every tag moved on and none has this slot: a hole in the data (an outage, a
                // missed scan), not an unchanged plant. Skip it; the next sample has a gap.
                let first = self
                    .pending
                    .iter()
                    .filter_map(|p| p.keys().next().copied())
                    .min()
                    .unwrap_or(n + 1);
                self.report.skipped_slots += (first - n) as u64;
                self.next = first;
                continue;
            }
            if !settled {
                if self.outage {
                    let first = self
                        .pending
                        .iter()
                        .filter_map(|p| p.keys().next().copied())
                        .min();
                    match first {
                        // Readings for this slot: publish it once due, the others held.
                        Some(f) if f <= n => {}
                        Some(f) if self.fresh_since_up => {
                            self.report.skipped_slots += (f - n) as u64;
                            self.next = f;
                            continue;
                        }
                        // Wait for the server.
                        _ => return None,
                    }
                }
                let (known, by_clock) = self.known_at(n)?;
                if now_s - known < self.lag_slots as f64 * self.dt
                    || (by_clock && self.last_alive < known)
                {
                    return None;
                }
            }
            self.next = n + 1;
            if let Some(s) = self.make(n) {
                return Some(s);
            }
        }
    }

    /// Build slot `n` from the readings in it; tags without one are held.
    fn make(&mut self, n: i64) -> Option<RecordSample> {
        if self.fresh_since_up {
            self.outage = false;
            self.fresh_since_up = false;
        }
        self.first_seen = self.first_seen.split_off(&(n + 1));
        let mut flags = Vec::new();
        let mut values = Vec::with_capacity(self.quality.len());
        let mut incomplete = false;
        for (tag, q) in self.quality.iter_mut().enumerate() {
            // Readings stamped before this slot that arrived after it was published are gone.
            let mine = self.pending[tag].remove(&n);
            while let Some((&k, _)) = self.pending[tag].first_key_value() {
                if k >= n {
                    break;
                }
                self.pending[tag].pop_first();
                self.report.late += 1;
            }
            let (value, kind) = match mine {
                Some(r) => {
                    self.last[tag] = Some((n, r.status));
                    match (r.status, r.value) {
                        (Status::Bad, _) | (_, None) => q.hold(QualityKind::Bad),
                        (Status::Good, v) => q.take(v),
                        (Status::Uncertain, v) => {
                            let (v, k) = q.take(v);
                            (v, Some(k.unwrap_or(QualityKind::Uncertain)))
                        }
                    }
                }
                None => {
                    incomplete = true;
                    match self.last[tag] {
                        // A server reports changes: no reading is the last one, unchanged.
                        Some((k, status)) if n - k <= self.stale_slots => {
                            let (v, kind) = if status == Status::Bad {
                                q.hold(QualityKind::Bad)
                            } else {
                                q.take(q.last_raw())
                            };
                            let kind = match (status, kind) {
                                (Status::Uncertain, None) => Some(QualityKind::Uncertain),
                                (_, k) => k,
                            };
                            (v, kind)
                        }
                        Some(_) => q.hold(QualityKind::Stale),
                        None => (None, None),
                    }
                }
            };
            if let Some(k) = kind {
                flags.push(QualityFlag {
                    signal: q.name.clone(),
                    kind: k,
                });
            }
            values.push(value);
        }
        if values.iter().any(Option::is_none) {
            self.report.leading_dropped += 1;
            return None;
        }
        self.report.incomplete += u64::from(incomplete);
        if self.last_published.is_some_and(|p| n - p >= 2) {
            flags.push(QualityFlag {
                signal: "t_s".into(),
                kind: QualityKind::Gap,
            });
        }
        self.last_published = Some(n);
        self.report.samples += 1;
        let v: Vec<f64> = values.into_iter().flatten().collect();
        Some(RecordSample::from_values(n as f64 * self.dt, &v, flags))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shared::table::{SignalSpec, TableSpec, Unit};

    fn aligner(n: usize) -> Aligner {
        let table = TableSpec {
            time_column: "t".into(),
            time_unit: "s".into(),
            dt_s: 1.0,
            p_atm_bar: 1.0,
            frozen_samples: 30,
        };
        let spec = SignalSpec {
            column: None,
            node: Some("ns=2;s=x".into()),
            unit: Unit::BarA,
            min: None,
            max: None,
        };
        let q = (0..n)
            .map(|i| SignalQuality::new(&format!("s{i}"), &spec, &table))
            .collect();
        Aligner::new(1.0, 2, 5, q)
    }

    fn r(tag: usize, stamp_s: f64, value: f64) -> Reading {
        Reading {
            tag,
            stamp_s,
            value: Some(value),
            status: Status::Good,
        }
    }

    fn kinds(s: &RecordSample) -> Vec<(String, QualityKind)> {
        s.flags.iter().map(|f| (f.signal.clone(), f.kind)).collect()
    }

    #[test]
    fn a_whole_scan_is_one_sample_whatever_order_its_tags_arrive_in() {
        let mut a = aligner(2);
        a.push(r(0, 100.0, 2.0), 0.0);
        assert!(a.pop(0.0).is_none(), "tag 1 has not arrived");
        a.push(r(1, 100.001, 3.0), 0.0);
        a.push(r(1, 101.0, 3.5), 0.0);
        let s = a.pop(0.0).unwrap();
        assert_eq!((s.t_s, s.p_pump_bar), (0.0, 2.0));
        assert!(s.flags.is_empty());
        assert!(a.pop(0.0).is_none(), "slot 1 lacks tag 0 and is not due");
        a.push(r(0, 101.0, 2.5), 0.0);
        let s = a.pop(0.0).unwrap();
        assert_eq!((s.t_s, s.p_pump_bar), (1.0, 2.5));
    }

    #[test]
    fn a_tag_that_stops_is_unchanged_for_a_while_then_stale_and_held() {
        let mut a = aligner(2);
        a.push(r(0, 0.0, 2.0), 0.0);
        a.push(r(1, 0.0, 3.0), 0.0);
        for k in 1..=10 {
            a.push(r(0, f64::from(k), 2.0 + f64::from(k)), 0.0);
        }
        assert_eq!(
            std::iter::from_fn(|| a.pop(1.9)).count(),
            1,
            "only slot 0 is whole"
        );
        // Two intervals after they arrived, slots 1..=10 are due without tag 1.
        let out: Vec<_> = std::iter::from_fn(|| a.pop(2.0)).collect();
        assert_eq!(out.len(), 10);
        let stale: Vec<bool> = out
            .iter()
            .map(|s| kinds(s).iter().any(|(_, k)| *k == QualityKind::Stale))
            .collect();
        assert_eq!(
            stale,
            [
                false, false, false, false, false, true, true, true, true, true
            ]
        );
        assert_eq!(a.report.incomplete, 10);
    }

    #[test]
    fn one_tags_burst_before_the_next_tags_is_still_one_sample_per_slot() {
        let mut a = aligner(2);
        for k in 0..20 {
            a.push(r(0, f64::from(k), 2.0), 0.0);
        }
        assert!(std::iter::from_fn(|| a.pop(0.1)).next().is_none());
        for k in 0..20 {
            a.push(r(1, f64::from(k), 3.0), 0.1);
        }
        let out: Vec<_> = std::iter::from_fn(|| a.pop(0.1)).collect();
        assert_eq!(out.len(), 20);
        assert_eq!(a.report.incomplete, 0);
        assert_eq!(a.report.late, 0);
    }

    #[test]
    fn bad_and_uncertain_readings_are_flagged_and_bad_ones_held() {
        let mut a = aligner(1);
        a.push(r(0, 0.0, 2.0), 0.0);
        a.push(
            Reading {
                status: Status::Bad,
                ..r(0, 1.0, 9.0)
            },
            0.0,
        );
        a.push(
            Reading {
                status: Status::Uncertain,
                ..r(0, 2.0, 2.2)
            },
            0.0,
        );
        a.push(r(0, 3.0, 2.3), 0.0);
        let out: Vec<_> = std::iter::from_fn(|| a.pop(0.0)).collect();
        let v: Vec<f64> = out.iter().map(|s| s.p_pump_bar).collect();
        assert_eq!(v, [2.0, 2.0, 2.2, 2.3]);
        assert_eq!(kinds(&out[1]), [("s0".into(), QualityKind::Bad)]);
        assert_eq!(kinds(&out[2]), [("s0".into(), QualityKind::Uncertain)]);
        assert!(out[3].flags.is_empty());
    }

    #[test]
    fn an_outage_makes_no_samples_and_the_first_after_it_carries_a_gap() {
        let mut a = aligner(1);
        a.push(r(0, 0.0, 2.0), 0.0);
        a.push(r(0, 1.0, 2.1), 1.0);
        a.push(r(0, 2.0, 2.2), 2.0);
        assert_eq!(std::iter::from_fn(|| a.pop(2.0)).count(), 3);
        a.link(false, 2.5);
        assert!(a.pop(300.0).is_none(), "no sample while the link is down");
        a.link(true, 300.0);
        a.push(r(0, 300.0, 2.9), 300.0);
        let s = a.pop(300.0).unwrap();
        assert_eq!(s.t_s, 300.0);
        assert_eq!(kinds(&s), [("t_s".into(), QualityKind::Gap)]);
        assert_eq!(a.report.skipped_slots, 297);
    }

    #[test]
    fn a_silent_server_on_a_live_link_still_gives_samples_by_the_clock() {
        let mut a = aligner(1);
        a.push(r(0, 0.0, 2.0), 0.0);
        assert!(a.pop(0.0).is_some());
        // Nothing changes for 4 s of wall time, and the server's keep-alives say it is there:
        // slots 1 and 2 are due by the clock.
        a.alive(1.0);
        assert!(a.pop(4.0).is_some(), "slot 1: heard from after it");
        assert!(a.pop(4.0).is_none(), "slot 2: not heard from since it");
        a.alive(3.0);
        let out: Vec<_> = std::iter::from_fn(|| a.pop(4.0)).collect();
        assert_eq!(out.len(), 1, "{:?}", a.report);
        assert!(
            out.iter()
                .all(|s| s.p_pump_bar == 2.0 && s.flags.is_empty())
        );
        // And a reading stamped in a slot already published is late, not a new sample.
        a.push(r(0, 1.0, 5.0), 4.0);
        assert_eq!(a.report.late, 1);
    }

    #[test]
    fn a_silent_network_makes_no_samples_and_what_it_held_fills_them() {
        let mut a = aligner(1);
        a.push(r(0, 0.0, 2.0), 0.0);
        assert!(a.pop(0.0).is_some());
        // The network drops (the session has not noticed yet): no keep-alive, no reading,
        // for 12 s. Nothing is made from the last value.
        assert!(a.pop(12.0).is_none(), "{:?}", a.report);
        // It comes back with what it held: every slot from its own reading, none late.
        for k in 1..=12 {
            a.push(r(0, f64::from(k), 2.0 + 0.01 * f64::from(k)), 12.1);
        }
        let out: Vec<f64> = std::iter::from_fn(|| a.pop(14.5))
            .map(|s| s.p_pump_bar)
            .collect();
        assert_eq!(
            out,
            (1..=12)
                .map(|k| 2.0 + 0.01 * f64::from(k))
                .collect::<Vec<_>>()
        );
        assert_eq!((a.report.late, a.report.incomplete), (0, 0));
    }
}
