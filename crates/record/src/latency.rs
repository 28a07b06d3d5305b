//! The compensation latency as the recorder hears it, the way `dyad demo` times it
//! (proto/README.md, Event): from the receive time of the partner state that caused a
//! plan (a `compensation` event's `data.cause`) to the receive time of the first state of
//! a target whose `applied_command` names one of the event's `command_ids`.

use std::collections::{BTreeMap, VecDeque};

use dyad_proto::messages::{Event, EventKind};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// One compensation timed, on the recording's latency channel.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct CompensationLatency {
    /// Receive time of the causing state to receive time of the first state reporting a
    /// command of the plan applied (s, wall clock of the recorder).
    pub latency_s: f64,
    /// The partner whose state caused the plan, and that state's `header.seq`.
    pub cause_partner: String,
    pub cause_seq: u64,
    /// The coordinator epoch and the command the answering state applied.
    pub epoch: u64,
    pub command_id: u64,
    /// The partner that applied it.
    pub applied_by: String,
}

/// Where one compensation's time went (µs; the demo report's
/// `compensation_stages_us`). The coordinator's and the agent's stages are timed in their
/// own processes (their events' `data.stages_us`, proto/README.md, Event); `network` is
/// what the listener's latency leaves: the command's hop to the agent and the applied
/// state's hop to the listener (the causing state reaches the coordinator and the
/// listener at about the same time).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stages {
    /// The listener's latency: causing state heard → applied state heard.
    pub total: f64,
    /// The causing state in the coordinator's queue (callback → its loop).
    pub coordinator_queued: f64,
    /// Admission and plan.
    pub coordinator_decided: f64,
    /// The gain commands' puts.
    pub coordinator_published: f64,
    /// The command in the agent's queue (callback → its check).
    pub agent_queued: f64,
    /// The command checked and applied.
    pub agent_applied: f64,
    /// The state that reports it, made and put.
    pub agent_state_published: f64,
    /// `total` minus the six above.
    pub network: f64,
}

impl Stages {
    /// The stages in the order a compensation passes them (every field but `total`), as
    /// the report names them.
    pub const NAMES: [&'static str; 7] = [
        "coordinator_queued",
        "coordinator_decided",
        "coordinator_published",
        "agent_queued",
        "agent_applied",
        "agent_state_published",
        "network",
    ];
}

/// What the matcher reads of a partner state.
#[derive(Deserialize)]
struct StateView {
    header: HeaderView,
    #[serde(default)]
    applied_command: Option<CommandView>,
}

#[derive(Deserialize)]
struct HeaderView {
    sender: String,
    seq: u64,
}

#[derive(Clone, Copy, Deserialize)]
struct CommandView {
    epoch: u64,
    command_id: u64,
}

/// What the matcher reads of an event.
#[derive(Deserialize)]
struct EventView {
    kind: String,
    #[serde(default)]
    data: Option<serde_json::Value>,
}

/// A compensation heard but not matched yet.
struct Open {
    cause: (String, u64),
    epoch: u64,
    ids: Vec<u64>,
}

/// Matches causes, compensation events and applied commands whatever order they arrive
/// in; every time is a receive time (ns).
#[derive(Default)]
pub struct LatencyMatcher {
    arrivals: BTreeMap<(String, u64), u64>,
    order: VecDeque<(String, u64)>,
    /// First arrival of a state applying (epoch, command id), and who applied it.
    applied: BTreeMap<(u64, u64), (u64, String)>,
    open: Vec<Open>,
}

impl LatencyMatcher {
    /// States remembered: far more than arrive between a cause and its answer.
    const REMEMBERED: usize = 20_000;
    /// Open compensations remembered (a cause never heard must not grow the list forever).
    const OPEN_MAX: usize = 1_000;

    /// A partner state's payload received at `at` (ns); the latencies it completes.
    pub fn on_state(&mut self, payload: &[u8], at: u64) -> Vec<CompensationLatency> {
        let Ok(s) = serde_json::from_slice::<StateView>(payload) else {
            return Vec::new();
        };
        let applied = s.applied_command.map(|c| (c.epoch, c.command_id));
        self.on_partner_state(&s.header.sender, s.header.seq, applied, at)
    }

    /// A partner state already decoded — its sender, `header.seq` and `applied_command`
    /// as (epoch, command id) — received at `at` (ns); the latencies it completes.
    pub fn on_partner_state(
        &mut self,
        sender: &str,
        seq: u64,
        applied: Option<(u64, u64)>,
        at: u64,
    ) -> Vec<CompensationLatency> {
        let key = (sender.to_string(), seq);
        if self.arrivals.insert(key.clone(), at).is_none() {
            self.order.push_back(key);
        }
        while self.order.len() > Self::REMEMBERED {
            if let Some(old) = self.order.pop_front() {
                self.arrivals.remove(&old);
            }
        }
        if let Some(cmd) = applied {
            self.applied
                .entry(cmd)
                .or_insert_with(|| (at, sender.to_string()));
        }
        self.complete()
    }

    /// An event's payload; the latencies it completes (a compensation whose cause and
    /// answer were both heard already).
    pub fn on_event(&mut self, payload: &[u8]) -> Vec<CompensationLatency> {
        let Ok(e) = serde_json::from_slice::<EventView>(payload) else {
            return Vec::new();
        };
        if e.kind != "compensation" {
            return Vec::new();
        }
        self.on_compensation(e.data.as_ref())
    }

    /// An event already decoded; the latencies it completes.
    pub fn on_event_msg(&mut self, e: &Event) -> Vec<CompensationLatency> {
        if e.kind != EventKind::Compensation {
            return Vec::new();
        }
        self.on_compensation(e.data.as_ref())
    }

    /// A `compensation` event's `data`: its cause (sender and seq), epoch and command ids.
    fn on_compensation(&mut self, data: Option<&serde_json::Value>) -> Vec<CompensationLatency> {
        let Some(data) = data else {
            return Vec::new();
        };
        let cause = data.get("cause").and_then(|c| {
            Some((
                c.get("partner")?.as_str()?.to_string(),
                c.get("seq")?.as_u64()?,
            ))
        });
        let epoch = data.get("epoch").and_then(serde_json::Value::as_u64);
        let ids: Vec<u64> = data
            .get("command_ids")
            .and_then(serde_json::Value::as_array)
            .map(|a| a.iter().filter_map(serde_json::Value::as_u64).collect())
            .unwrap_or_default();
        if let (Some(cause), Some(epoch)) = (cause, epoch)
            && !ids.is_empty()
        {
            self.open.push(Open { cause, epoch, ids });
            if self.open.len() > Self::OPEN_MAX {
                self.open.remove(0);
            }
        }
        self.complete()
    }

    fn complete(&mut self) -> Vec<CompensationLatency> {
        let (arrivals, applied) = (&self.arrivals, &self.applied);
        let mut done = Vec::new();
        self.open.retain(|o| {
            let Some(&t0) = arrivals.get(&o.cause) else {
                return true;
            };
            let Some((id, (t1, by))) = o
                .ids
                .iter()
                .filter_map(|id| applied.get(&(o.epoch, *id)).map(|a| (*id, a)))
                .min_by_key(|(_, (t, _))| *t)
            else {
                return true;
            };
            done.push(CompensationLatency {
                // Over different paths the answer may overtake its cause by a few µs.
                latency_s: t1.saturating_sub(t0) as f64 * 1e-9,
                cause_partner: o.cause.0.clone(),
                cause_seq: o.cause.1,
                epoch: o.epoch,
                command_id: id,
                applied_by: by.clone(),
            });
            false
        });
        done
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `Stages::NAMES` and `total` are exactly the report's keys (as a set: serde_json's
    /// map does not keep field order).
    #[test]
    fn stage_names_are_the_report_keys() -> Result<(), serde_json::Error> {
        let value = serde_json::to_value(Stages::default())?;
        let mut keys: Vec<&str> = value
            .as_object()
            .map(|o| o.keys().map(String::as_str).collect())
            .unwrap_or_default();
        let mut expected = vec!["total"];
        expected.extend(Stages::NAMES);
        keys.sort_unstable();
        expected.sort_unstable();
        assert_eq!(keys, expected);
        Ok(())
    }

    fn state(sender: &str, seq: u64, applied: Option<(u64, u64)>) -> Vec<u8> {
        let mut s = serde_json::json!({ "header": { "schema": 1, "sender": sender, "stamp": 0.0, "seq": seq } });
        if let Some((epoch, id)) = applied {
            s["applied_command"] = serde_json::json!({ "epoch": epoch, "command_id": id });
        }
        s.to_string().into_bytes()
    }

    fn compensation(cause: (&str, u64), epoch: u64, ids: &[u64]) -> Vec<u8> {
        serde_json::json!({
            "header": { "schema": 1, "sender": "coordinator", "stamp": 0.0, "seq": 0 },
            "kind": "compensation", "message": "m",
            "data": { "cause": { "partner": cause.0, "seq": cause.1 }, "epoch": epoch, "command_ids": ids },
        })
        .to_string()
        .into_bytes()
    }

    #[test]
    fn compensations_are_timed_in_any_arrival_order() {
        let ms = |k: u64| k * 1_000_000;
        let mut m = LatencyMatcher::default();
        assert!(m.on_state(&state("left", 7, None), ms(10)).is_empty());
        assert!(m.on_event(&compensation(("left", 7), 1, &[4])).is_empty());
        let done = m.on_state(&state("right", 3, Some((1, 4))), ms(13));
        assert_eq!(done.len(), 1);
        assert!((done[0].latency_s - 0.003).abs() < 1e-12);
        assert_eq!(done[0].applied_by, "right");
        // The answer and the cause before the event.
        let mut m = LatencyMatcher::default();
        m.on_state(&state("right", 4, Some((2, 9))), ms(25));
        m.on_state(&state("left", 8, None), ms(20));
        let done = m.on_event(&compensation(("left", 8), 2, &[9]));
        assert_eq!(done.len(), 1);
        assert!((done[0].latency_s - 0.005).abs() < 1e-12);
        // Another epoch's command does not answer it.
        let mut m = LatencyMatcher::default();
        m.on_state(&state("left", 1, None), 0);
        m.on_state(&state("right", 1, Some((1, 2))), ms(1));
        assert!(m.on_event(&compensation(("left", 1), 3, &[2])).is_empty());
        // Garbage is ignored.
        assert!(m.on_state(b"not json", 0).is_empty());
        assert!(m.on_event(b"{}").is_empty());
    }
}
