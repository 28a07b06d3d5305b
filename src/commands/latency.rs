//! Compensation latency as a listener on the bus measures it (`dyad demo`'s report,
//! `dyad status`): [`dyad_record::LatencyMatcher`] — the one matcher, also the
//! recordings' latency channel — on this process's monotonic clock; and each timed
//! compensation's stages, as the coordinator and the applying agent report them in their
//! events' `data.stages_us` (proto/README.md, Event).

use std::collections::BTreeMap;
use std::time::Instant;

use dyad_proto::messages::{Event, EventKind};
use dyad_record::Stages;

/// The matcher with arrival times counted from when this listener started.
pub struct Latencies {
    matcher: dyad_record::LatencyMatcher,
    origin: Instant,
    /// Each matched compensation's latency (s), in the order they completed.
    pub latencies: Vec<f64>,
    /// Each one's (epoch, command id applied), in the same order.
    answered: Vec<(u64, u64)>,
    /// `stages_us` of the coordinator's compensation events and of the agents'
    /// command-applied events, by (epoch, command id).
    coordinator: BTreeMap<(u64, u64), serde_json::Value>,
    agent: BTreeMap<(u64, u64), serde_json::Value>,
}

impl Default for Latencies {
    fn default() -> Self {
        Latencies {
            matcher: dyad_record::LatencyMatcher::default(),
            origin: Instant::now(),
            latencies: Vec::new(),
            answered: Vec::new(),
            coordinator: BTreeMap::new(),
            agent: BTreeMap::new(),
        }
    }
}

/// Stages remembered per side: far more than a run compensates.
const STAGES_REMEMBERED: usize = 10_000;

impl Latencies {
    /// A partner state (its sender, seq and applied (epoch, command id)) arrived `at`.
    pub fn on_state(&mut self, sender: &str, seq: u64, applied: Option<(u64, u64)>, at: Instant) {
        let ns = at.saturating_duration_since(self.origin).as_nanos();
        let done = self.matcher.on_partner_state(
            sender,
            seq,
            applied,
            u64::try_from(ns).unwrap_or(u64::MAX),
        );
        self.record(done);
    }

    pub fn on_event(&mut self, e: &Event) {
        self.keep_stages(e);
        let done = self.matcher.on_event_msg(e);
        self.record(done);
    }

    fn record(&mut self, done: Vec<dyad_record::CompensationLatency>) {
        for d in done {
            self.latencies.push(d.latency_s);
            self.answered.push((d.epoch, d.command_id));
        }
    }

    /// Keeps an event's `stages_us` under each command it names.
    fn keep_stages(&mut self, e: &Event) {
        let Some(data) = &e.data else { return };
        let Some(stages) = data.get("stages_us") else {
            return;
        };
        let epoch = data.get("epoch").and_then(serde_json::Value::as_u64);
        let (side, ids): (_, Vec<u64>) = match e.kind {
            EventKind::Compensation | EventKind::Relaxation => (
                &mut self.coordinator,
                data.get("command_ids")
                    .and_then(serde_json::Value::as_array)
                    .map(|a| a.iter().filter_map(serde_json::Value::as_u64).collect())
                    .unwrap_or_default(),
            ),
            EventKind::CommandApplied => (
                &mut self.agent,
                data.get("command_id")
                    .and_then(serde_json::Value::as_u64)
                    .into_iter()
                    .collect(),
            ),
            _ => return,
        };
        let Some(epoch) = epoch else { return };
        if side.len() >= STAGES_REMEMBERED {
            return;
        }
        for id in ids {
            side.insert((epoch, id), stages.clone());
        }
    }

    /// The stages of every timed compensation whose coordinator and agent both reported
    /// theirs, in the order of [`Self::latencies`].
    pub fn stages(&self) -> Vec<Stages> {
        let us = |v: &serde_json::Value, k: &str| v.get(k).and_then(serde_json::Value::as_f64);
        self.latencies
            .iter()
            .zip(&self.answered)
            .filter_map(|(&total, key)| {
                let (c, a) = (self.coordinator.get(key)?, self.agent.get(key)?);
                let mut s = Stages {
                    total: total * 1e6,
                    coordinator_queued: us(c, "queued")?,
                    coordinator_decided: us(c, "decided")?,
                    coordinator_published: us(c, "published")?,
                    agent_queued: us(a, "queued")?,
                    agent_applied: us(a, "applied")?,
                    agent_state_published: us(a, "state_published")?,
                    network: 0.0,
                };
                s.network = s.total
                    - s.coordinator_queued
                    - s.coordinator_decided
                    - s.coordinator_published
                    - s.agent_queued
                    - s.agent_applied
                    - s.agent_state_published;
                Some(s)
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dyad_proto::Header;

    fn event(kind: EventKind, data: serde_json::Value) -> Event {
        Event {
            header: Header {
                schema: dyad_proto::SCHEMA_VERSION,
                sender: "x".into(),
                stamp: 0.0,
                seq: 0,
            },
            kind,
            partner: None,
            message: "m".into(),
            data: Some(data),
        }
    }

    /// A compensation heard whole — cause, the coordinator's event, the applied state and
    /// the agent's event after it — is split into its stages, and what the processes do
    /// not account for is the network's.
    #[test]
    fn a_timed_compensation_is_split_into_its_stages() {
        let mut l = Latencies::default();
        let t0 = l.origin;
        let ms = |k: u64| t0 + std::time::Duration::from_micros(k * 1000);
        l.on_state("left", 7, None, ms(10));
        l.on_event(&event(
            EventKind::Compensation,
            serde_json::json!({
                "cause": { "partner": "left", "seq": 7 }, "epoch": 3, "command_ids": [1, 2],
                "stages_us": { "queued": 10.0, "decided": 200.0, "published": 30.0 },
            }),
        ));
        l.on_state("right", 40, Some((3, 2)), ms(11));
        assert_eq!(l.latencies.len(), 1);
        assert!(
            l.stages().is_empty(),
            "the agent's stages are not heard yet"
        );
        l.on_event(&event(
            EventKind::CommandApplied,
            serde_json::json!({
                "epoch": 3, "command_id": 2,
                "stages_us": { "queued": 20.0, "applied": 40.0, "state_published": 100.0 },
            }),
        ));
        let s = l.stages();
        assert_eq!(s.len(), 1);
        assert!((s[0].total - 1000.0).abs() < 1e-6, "{}", s[0].total);
        assert!((s[0].network - 600.0).abs() < 1e-6, "{}", s[0].network);
        assert_eq!(s[0].agent_state_published, 100.0);
    }
}
