//! What the team side tells the others: the events of applied and refused commands, the
//! safe hold, the coordinator's contact and slowed stiffening, each counted and rate-capped.

use super::*;

impl Outbox {
    pub(crate) fn new(id: Id) -> Outbox {
        Outbox {
            headers: HeaderSource::new(id.clone()),
            id,
            events: Vec::new(),
            counters: RejectCounters::new(),
            applied: 0,
            refusal_window: (Instant::now(), 0),
        }
    }

    /// The `command_applied` event of a command the loop applied, with its stages (µs):
    /// arrival → admission (`queued`), admission → the loop's application told back
    /// (`applied`: at most a tick and the doorbell); the state's put is added once it is
    /// done.
    pub(super) fn applied(
        &mut self,
        now: f64,
        id: &Id,
        cmd: &Command,
        arrival: &Arrival,
        picked: Instant,
    ) {
        self.applied += 1;
        self.events.push(Event {
            header: self.headers.next(now),
            kind: EventKind::CommandApplied,
            partner: Some(id.to_string()),
            message: format!(
                "{id} applied command (epoch {}, id {}): {}",
                cmd.epoch, cmd.command_id, cmd.reason
            ),
            data: Some(serde_json::json!({
                "epoch": cmd.epoch, "command_id": cmd.command_id,
                "ramp_start": cmd.ramp_start, "ramp_duration": cmd.ramp_duration,
                "stages_us": {
                    "queued": micros(picked.saturating_duration_since(arrival.arrived)),
                    "applied": micros(picked.elapsed()),
                },
            })),
        });
    }

    /// The state that reports the commands just applied went out `took` after they were:
    /// their events' `stages_us.state_published` (µs).
    pub(super) fn state_published(&mut self, took: Duration) {
        for e in &mut self.events {
            if e.kind != EventKind::CommandApplied {
                continue;
            }
            if let Some(stages) = e
                .data
                .as_mut()
                .and_then(|d| d.get_mut("stages_us"))
                .and_then(serde_json::Value::as_object_mut)
                && !stages.contains_key("state_published")
            {
                stages.insert("state_published".into(), micros(took).into());
            }
        }
    }

    /// The alarm of the safe hold.
    pub(super) fn safe_hold(&mut self, now: f64, hold: dyad_decide::SafeHold, missed: u64) {
        let id = &self.id;
        tracing::error!(arm = %id, missed = hold.missed_in_a_row, since = hold.since, "safe hold: gains and posture held, no gain command applied until restarted");
        self.events.push(Event {
            header: self.headers.next(now),
            kind: EventKind::Alarm,
            partner: Some(id.to_string()),
            message: format!(
                "{id} safe hold: {} control ticks missed in a row; gains and posture held, no gain command applied until restarted",
                hold.missed_in_a_row
            ),
            data: Some(serde_json::json!({
                "alarm": "safe_hold", "missed_in_a_row": hold.missed_in_a_row,
                "missed_ticks": missed, "since": hold.since,
            })),
        });
    }

    /// The alarm of a robot that stopped the motion or a link that failed: the arm is in
    /// its safe hold, and says why.
    pub(crate) fn robot_stopped(&mut self, now: f64, why: &str) {
        let id = &self.id;
        tracing::error!(arm = %id, why, "the robot link ended: safe hold");
        self.events.push(Event {
            header: self.headers.next(now),
            kind: EventKind::Alarm,
            partner: Some(id.to_string()),
            message: format!("{id} safe hold: {why}"),
            data: Some(serde_json::json!({ "alarm": "robot_stopped", "why": why, "since": now })),
        });
    }

    /// The coordinator-lost alarm (an `alarm` event) or its clearing (`alarm_cleared`),
    /// `data.alarm = "coordinator_lost"`, with the wall time of the decision (`unix_s`).
    pub(super) fn contact(
        &mut self,
        now: f64,
        coordinator: &Id,
        change: ContactChange,
        timeout: f64,
    ) {
        let id = &self.id;
        let event = match change {
            ContactChange::Lost(lost) => {
                let silent = lost.detected - lost.last_heard;
                warn!(arm = %id, %coordinator, cause = lost.cause.as_str(), silent_s = silent, "coordinator lost: gains held, control goes on");
                Event {
                    header: self.headers.next(now),
                    kind: EventKind::Alarm,
                    partner: Some(id.to_string()),
                    message: format!(
                        "{id}: coordinator {coordinator} lost ({}; no team status for {silent:.3} s); gains held, control goes on",
                        lost.cause.as_str()
                    ),
                    data: Some(serde_json::json!({
                        "alarm": "coordinator_lost", "coordinator": coordinator.as_str(),
                        "cause": lost.cause.as_str(), "silent_s": silent, "timeout_s": timeout,
                        "unix_s": dyad_proto::unix_now(),
                    })),
                }
            }
            ContactChange::Back { lost, at } => {
                let lost_for = at - lost.detected;
                info!(arm = %id, %coordinator, lost_for_s = lost_for, "coordinator back");
                Event {
                    header: self.headers.next(now),
                    kind: EventKind::AlarmCleared,
                    partner: Some(id.to_string()),
                    message: format!(
                        "{id}: coordinator {coordinator} back after {:.3} s without a team status",
                        at - lost.last_heard
                    ),
                    data: Some(serde_json::json!({
                        "alarm": "coordinator_lost", "coordinator": coordinator.as_str(),
                        "silent_s": at - lost.last_heard, "lost_for_s": lost_for,
                        "unix_s": dyad_proto::unix_now(),
                    })),
                }
            }
        };
        self.events.push(event);
    }

    /// The event of a stiffening the energy tank slows.
    pub(super) fn stiffening_slowed(&mut self, now: f64, slowed: dyad_decide::StiffeningSlowed) {
        let id = &self.id;
        warn!(arm = %id, level_j = slowed.level, minimum_j = slowed.minimum, "energy tank: a stiffening it cannot pay for is slowed");
        self.events.push(Event {
            header: self.headers.next(now),
            kind: EventKind::StiffeningSlowed,
            partner: Some(id.to_string()),
            message: format!(
                "{id}: its energy tank ({:.4} J, minimum {:.4} J) cannot pay for the stiffening; slowed until the damping refills it",
                slowed.level, slowed.minimum
            ),
            data: Some(serde_json::json!({
                "since": slowed.since, "level_j": slowed.level, "minimum_j": slowed.minimum,
            })),
        });
    }

    /// Counts a refusal; logs it and announces it as an event while within
    /// [`REFUSAL_EVENTS`] a second.
    pub(crate) fn refuse(&mut self, now: f64, key: &str, rej: &Rejection) {
        self.counters.record(rej.reason);
        let (since, n) = &mut self.refusal_window;
        if since.elapsed() >= Duration::from_secs(1) {
            *since = Instant::now();
            *n = 0;
        }
        if *n >= REFUSAL_EVENTS {
            return;
        }
        *n += 1;
        warn!(
            arm = %self.id, key, reason = rej.reason.as_str(), detail = %rej.detail,
            "rejected a message"
        );
        let e = rejected_event(
            &mut self.headers,
            now,
            &self.id,
            key,
            rej.reason,
            &rej.detail,
            1,
        );
        self.events.push(e);
    }

    /// Events for what the bus refused or dropped since the last call (decoding, budgets):
    /// one per reason with the count, and a `flooding` event per key newly over budget.
    pub(super) fn bus_refusals(
        &mut self,
        links: &Links,
        seen: &mut BTreeMap<&'static str, u64>,
        now: f64,
        team: &Id,
    ) {
        let key = keys::partner_gains(team, &self.id);
        for (reason, n) in links.bus_counters.snapshot() {
            let was = seen.entry(reason).or_insert(0_u64);
            if n > *was {
                let r = RejectReason::ALL
                    .iter()
                    .copied()
                    .find(|r| r.as_str() == reason)
                    .unwrap_or(RejectReason::Malformed);
                let e = rejected_event(
                    &mut self.headers,
                    now,
                    &self.id,
                    &key,
                    r,
                    "refused or dropped on arrival",
                    n - *was,
                );
                self.events.push(e);
                *was = n;
            }
        }
        for f in links.floods.take_new() {
            warn!(arm = %self.id, key = %f.key, dropped = f.dropped, "flooding: dropping messages unread");
            self.events.push(Event {
                header: self.headers.next(now),
                kind: EventKind::Flooding,
                partner: Some(self.id.to_string()),
                message: format!(
                    "{} is over its budget of {} messages/s: {} dropped unread",
                    f.key, f.budget.rate, f.dropped
                ),
                data: Some(serde_json::json!({
                    "key": f.key, "dropped": f.dropped, "budget_per_s": f.budget.rate,
                })),
            });
        }
    }
}

fn rejected_event(
    headers: &mut HeaderSource,
    now: f64,
    id: &Id,
    key: &str,
    reason: RejectReason,
    detail: &str,
    count: u64,
) -> Event {
    let detail: String = detail
        .chars()
        .filter(|c| !c.is_control())
        .take(512)
        .collect();
    Event {
        header: headers.next(now),
        kind: EventKind::Rejected,
        partner: Some(id.to_string()),
        message: format!("{id} rejected {count} message(s) on {key}: {reason}"),
        data: Some(
            serde_json::json!({ "reason": reason.as_str(), "key": key, "detail": detail, "count": count }),
        ),
    }
}
