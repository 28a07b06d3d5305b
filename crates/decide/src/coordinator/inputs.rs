//! The coordinator's inputs: liveliness, configurations and states of the partners, and
//! the periodic tick; each says whether a plan is due (triggers, the dead band, flapping).

use super::*;

impl Coordinator {
    pub(super) fn request_plan(&mut self, timing: Option<Timing>) {
        let merged = match (self.pending, timing) {
            // An announced ramp keeps its timing; otherwise the most urgent wins.
            (Some(Some(t @ Timing::Announced { .. })), _) => Some(t),
            (_, Some(t)) => Some(t),
            (Some(old), None) => old,
            (None, None) => None,
        };
        self.pending = Some(merged);
    }

    /// A liveliness change.
    pub fn on_liveness(&mut self, id: Id, alive: bool) -> Outputs {
        let mut out = Outputs::default();
        if id == self.id {
            return out;
        }
        let rec = self.partners.entry(id.clone()).or_default();
        if rec.alive == alive {
            return out;
        }
        rec.alive = alive;
        out.status_changed = true;
        if alive {
            tracing::info!(partner = %id, "partner joined");
            let e = self.event(
                EventKind::PartnerJoined,
                Some(id.as_str()),
                format!("{id} is alive"),
            );
            out.events.push(e);
            out.events
                .extend(self.clear(AlarmKind::PartnerLost, Some(&id)));
        } else {
            tracing::warn!(partner = %id, "partner lost: its liveliness token vanished");
            let e = self.event(
                EventKind::PartnerLost,
                Some(id.as_str()),
                format!("{id}'s liveliness token vanished"),
            );
            out.events.push(e);
            out.events.extend(self.raise(
                AlarmKind::PartnerLost,
                Some(&id),
                format!("{id} is gone (liveliness token vanished)"),
            ));
        }
        if self.cfg.lost_robot == LostRobot::Compensate {
            self.request_plan(Some(Timing::Unannounced));
            out.merge(self.maybe_plan());
        }
        out
    }

    /// A partner's configuration (weight, whether it compensates).
    pub fn on_config(&mut self, id: Id, config: PartnerConfig) -> Outputs {
        let rec = self.partners.entry(id.clone()).or_default();
        let changed = rec
            .config
            .as_ref()
            .is_none_or(|c| c.compensates != config.compensates || c.weight != config.weight);
        tracing::info!(partner = %id, compensates = config.compensates, weight = config.weight, "partner config");
        rec.config = Some(config);
        if changed {
            self.request_plan(None);
        }
        Outputs::default()
    }

    /// A validated, fresh partner state from `id` (the key's id), converted once here.
    pub fn on_state(&mut self, id: Id, state: PartnerState) -> Outputs {
        let state = crate::wire::from_state(&state);
        let stamp = state.header.stamp;
        self.partners.entry(id.clone()).or_default().last_stamp = Some(stamp);
        self.update_clock();
        let now = self.now;
        let dead_band = self.cfg.dead_band;
        let rec = self.partners.entry(id.clone()).or_default();
        let first = rec.state.is_none();
        note_ramp(rec, &id, &state);
        let kind = state.kind;
        let seq = state.header.seq;
        let applied = state.applied_command;
        rec.receive(state);
        let planned = (self.planned_own.get(&id), self.planned_human.get(&id));
        let (trigger, timing, direction) = state_change(rec, kind, first, dead_band, planned);
        let mut out = Outputs::default();
        if first {
            tracing::info!(partner = %id, kind = ?kind, stamp, "first state");
            out.status_changed = true;
        }
        if trigger && !first {
            out.events.extend(self.note_trigger(&id, now, direction));
        }
        let held = self
            .partners
            .get(&id)
            .is_some_and(|r| r.flapping_since.is_some());
        if trigger && !held {
            if !first {
                self.cause = Some((id.to_string(), seq));
                self.trigger_stamp = Some(self.trigger_stamp.map_or(stamp, |s| s.max(stamp)));
            }
            self.snapshot = match timing {
                // The first unhurried cause's instant: a later one (a person's next
                // estimate) neither postpones the plan nor moves what it is made from.
                Some(Timing::Announced { .. } | Timing::Human) => {
                    Some(self.snapshot.unwrap_or(stamp))
                }
                // Urgent: from what there is.
                _ => None,
            };
            self.request_plan(timing);
        }
        if self.not_applied(&id, stamp, applied) {
            self.request_plan(Some(Timing::Unannounced));
        }
        out.merge(self.unflap());
        out.merge(self.maybe_plan());
        out
    }

    /// Whether the command last sent to `id` is due and its state stamped `stamp` still
    /// names an older one (`applied`): then it is forgotten, so that the next plan is
    /// sent again — at most [`RESEND_LIMIT`] times in a row; a state naming it (or a
    /// newer one) applied ends the wait.
    fn not_applied(
        &mut self,
        id: &Id,
        stamp: f64,
        applied: Option<dyad_proto::CommandRef>,
    ) -> bool {
        let Some(&(sent, start)) = self.awaiting.get(id.as_str()) else {
            return false;
        };
        let due = start + NOT_APPLIED_AFTER;
        if applied.is_some_and(|a| a.epoch == sent.epoch && a.command_id >= sent.command_id) {
            self.awaiting.remove(id.as_str());
            self.resent.remove(id.as_str());
            return false;
        }
        if stamp < due {
            return false;
        }
        self.awaiting.remove(id.as_str());
        let resent = self.resent.entry(id.to_string()).or_default();
        if *resent >= RESEND_LIMIT {
            tracing::warn!(partner = %id, command_id = sent.command_id, resent = *resent, "command not applied again: not sent again until the plan changes");
            return false;
        }
        *resent += 1;
        tracing::warn!(partner = %id, command_id = sent.command_id, ?applied, stamp, "command not applied (refused or lost, see the partner's rejected tally): sending the plan again");
        self.last_sent.remove(id.as_str());
        true
    }

    /// Records a trigger of `id` going `direction`; raises the flapping alarm when its
    /// input reversed `flap_reversals` times within `flap_window`.
    fn note_trigger(&mut self, id: &Id, now: f64, direction: f64) -> Option<Event> {
        let window = self.cfg.flap_window;
        let limit = self.cfg.flap_reversals as usize;
        let rec = self.partners.get_mut(id)?;
        rec.triggers.push_back((now, direction));
        while rec.triggers.front().is_some_and(|(t, _)| now - t > window) {
            rec.triggers.pop_front();
        }
        if rec.flapping_since.is_some() || reversals(&rec.triggers) < limit {
            return None;
        }
        rec.flapping_since = Some(now);
        let n = rec.triggers.len();
        let mut e = self.raise(
            AlarmKind::Flapping,
            Some(id),
            format!(
                "{id}'s stiffness reversed {limit} times within {window} s: holding the plan instead of following it"
            ),
        );
        let mut flap = self.event(
            EventKind::Flapping,
            Some(id.as_str()),
            format!("{id} is flapping: {n} changes within {window} s, holding"),
        );
        flap.data = Some(serde_json::json!({
            "partner": id.as_str(), "changes": n, "window_s": window, "reversals": limit,
        }));
        tracing::warn!(partner = %id, changes = n, "flapping input: holding the plan");
        // One event for both: the alarm's, carrying the flapping details.
        if let Some(alarm) = e.as_mut() {
            alarm.data =
                Some(serde_json::json!({ "alarm": AlarmKind::Flapping, "flapping": flap.data }));
        }
        e.or(Some(flap))
    }

    /// Releases partners that kept one direction for `flap_window`: their current state
    /// is planned for.
    fn unflap(&mut self) -> Outputs {
        let now = self.now;
        let window = self.cfg.flap_window;
        let calm: Vec<Id> = self
            .partners
            .iter_mut()
            .filter_map(|(id, r)| {
                let since = r.flapping_since?;
                while r.triggers.front().is_some_and(|(t, _)| now - t > window) {
                    r.triggers.pop_front();
                }
                (now - since >= window && reversals(&r.triggers) == 0).then(|| id.clone())
            })
            .collect();
        let mut out = Outputs::default();
        for id in calm {
            if let Some(r) = self.partners.get_mut(&id) {
                r.flapping_since = None;
            }
            tracing::info!(partner = %id, "input steady again: following it");
            out.events
                .extend(self.clear(AlarmKind::Flapping, Some(&id)));
            out.status_changed = true;
            self.request_plan(Some(Timing::Unannounced));
        }
        out
    }

    /// Allows planning (after the grace period) and plans if anything is pending.
    pub fn enable_planning(&mut self) -> Outputs {
        if !self.planning {
            self.planning = true;
            tracing::info!(
                epoch = self.epoch,
                now = self.now,
                partners = self.partners.len(),
                "grace over: planning from the partners' current states"
            );
            let inherited = self.inherited_compensation();
            if self.expected.is_empty() && !inherited.is_empty() {
                // A restart: the plan they run was made for a team this coordinator may
                // not have heard whole yet, and a plan for part of it relaxes them.
                tracing::warn!(
                    partners = ?inherited,
                    "partners run an earlier coordinator's compensation and no expected_partners are configured: planning for the partners heard so far"
                );
            }
            self.request_plan(None);
        }
        self.maybe_plan()
    }

    /// Periodic housekeeping: staleness alarms; a pending plan.
    pub fn tick(&mut self) -> Outputs {
        let mut out = Outputs::default();
        let stale: Vec<(Id, bool)> = self
            .partners
            .iter()
            .filter(|(_, r)| r.state.is_some())
            .map(|(id, r)| (id.clone(), r.alive && self.is_stale(r)))
            .collect();
        for (id, silent) in stale {
            let robot = self
                .partners
                .get(&id)
                .and_then(|r| r.state.as_ref())
                .map(|s| s.kind)
                == Some(PartnerKind::Robot);
            let e = if silent {
                self.raise(
                    AlarmKind::PartnerSilent,
                    Some(&id),
                    format!(
                        "{id} is alive but its last state is older than {} s",
                        self.cfg.stale_after
                    ),
                )
            } else {
                self.clear(AlarmKind::PartnerSilent, Some(&id))
            };
            if let Some(e) = e {
                out.status_changed = true;
                out.events.push(e);
                // Heard again, its state re-plans by itself (its own gains moved).
                if silent && robot && self.cfg.lost_robot == LostRobot::Compensate {
                    self.request_plan(Some(Timing::Unannounced));
                }
            }
        }
        out.merge(self.unflap());
        out.merge(self.maybe_plan());
        out
    }

    pub(super) fn is_stale(&self, r: &PartnerRecord) -> bool {
        !r.alive
            || r.last_stamp
                .is_none_or(|s| self.now - s > self.cfg.stale_after)
    }
}

/// Announced ramps: the first one that has not ended by the state's stamp is what the
/// partner's own gains are heading to; one ended by then is forgotten. Judged at the
/// state's own time, not the coordinator's clock: the simulator's status runs ahead of the
/// states on a loaded host, and a state stamped before a step, heard after it, still shows
/// the old own gains, which read as an unannounced change back (two-pandas-weave over the
/// network: its 5 s step uncompensated until a re-plan, 19.1 µm against 0.002 µm offline,
/// where each state is heard at its stamp).
fn note_ramp(rec: &mut PartnerRecord, id: &Id, state: &PartnerView) {
    let at = state.header.stamp;
    if let Some(r) = state
        .planned_ramps
        .iter()
        .find(|r| r.start + r.duration > at)
    {
        if rec.ramp.as_ref() != Some(r) {
            tracing::info!(partner = %id, start = r.start, duration = r.duration, reason = %r.reason, "ramp announced");
        }
        rec.ramp = Some(r.clone());
    } else if rec
        .ramp
        .as_ref()
        .is_some_and(|r| r.start + r.duration <= at)
    {
        rec.ramp = None;
    }
}

/// Whether a partner's new state calls for a plan — a first state, or its stiffness moved
/// beyond the dead band from what the last plan assumed —, with the ramp timing that calls
/// for and which way it moved since the last plan (+1 stiffer, −1 weaker, 0 unknown).
fn state_change(
    rec: &PartnerRecord,
    kind: PartnerKind,
    first: bool,
    dead_band: f64,
    (planned_own, planned_human): (Option<&Matrix6<f64>>, Option<&Matrix3<f64>>),
) -> (bool, Option<Timing>, f64) {
    let mut timing = None;
    let mut trigger = first;
    // Which way the stiffness moved since the last plan (+1 stiffer, −1 weaker).
    let mut direction = 0.0;
    match kind {
        PartnerKind::Robot => {
            if let Some((own, announced)) = rec.state.as_ref().and_then(|st| effective_own(rec, st))
            {
                let planned = planned_own;
                let moved = planned.is_none_or(|p| differs(&own, p, dead_band.max(1e-9)));
                if let Some(p) = planned {
                    direction = (own.norm() - p.norm()).signum();
                }
                if moved && !first {
                    trigger = true;
                    timing = Some(match announced {
                        Some((start, duration)) => Timing::Announced { start, duration },
                        None => Timing::Unannounced,
                    });
                } else if moved {
                    timing =
                        announced.map(|(start, duration)| Timing::Announced { start, duration });
                }
            }
        }
        PartnerKind::Human => {
            if let Some((k, nominal)) = rec.state.as_ref().map(human_estimate) {
                let planned = planned_human;
                let moved = planned.is_none_or(|p| {
                    let d = (k - p).norm();
                    d > dead_band * nominal.norm() && d > 0.0
                });
                if let Some(p) = planned {
                    direction = (k.norm() - p.norm()).signum();
                }
                if moved {
                    trigger = true;
                    timing = Some(Timing::Human);
                }
            }
        }
    }
    (trigger, timing, direction)
}
