//! The coordinator's state machine, without I/O: it takes partner states, liveliness
//! changes and clock ticks, and says which gain commands, events and status to publish.
//! The coordinator daemon and the offline runner both drive it. The plans themselves
//! (who weakened, which gains compensate) are `dyad_team`'s.

use std::collections::{BTreeMap, BTreeSet};

use dyad_deviation::{BoxBounds, Envelope, Partner, Team};
use dyad_proto::{
    Alarm, AlarmKind, CompensationStatus, Event, EventKind, HeaderSource, Id, PartnerConfig,
    PartnerKind, PartnerState, PartnerSummary, PolytopeSummary, PredictionModel, TeamStatus,
};
use dyad_team::{HumanPartner, RobotPartner, TankBudget, TeamModel, TeamState};

use crate::prediction::human_estimate;
use crate::torque_rate::TorqueRateRamp;
use crate::wire::{Command, PartnerView, Ramp};
use nalgebra::{DVector, Matrix3, Matrix6, Vector3, Vector6};

mod inputs;
mod planning;
mod status;

/// What the daemon must publish after an input (its commands go out through
/// [`crate::wire::to_command`]).
#[derive(Debug, Default)]
pub struct Outputs {
    pub commands: Vec<Command>,
    pub events: Vec<Event>,
    /// The team status changed: publish it now rather than at the next period.
    pub status_changed: bool,
}

impl Outputs {
    pub fn merge_from(&mut self, other: Outputs) {
        self.merge(other);
    }

    fn merge(&mut self, other: Outputs) {
        self.commands.extend(other.commands);
        self.events.extend(other.events);
        self.status_changed |= other.status_changed;
    }
}

#[derive(Debug, Default)]
struct PartnerRecord {
    /// The latest state.
    state: Option<PartnerView>,
    /// The states before it, oldest first (at most [`RECENT_STATES`]): an unhurried plan
    /// is made from each partner's state of one instant ([`PartnerRecord::state_at`]).
    earlier: std::collections::VecDeque<PartnerView>,
    last_stamp: Option<f64>,
    /// Recent triggers: (time, direction of the stiffness change, +1 or −1).
    triggers: std::collections::VecDeque<(f64, f64)>,
    /// Since when its input has been flapping (held, not followed).
    flapping_since: Option<f64>,
    alive: bool,
    config: Option<PartnerConfig>,
    /// The announced ramp being compensated (its target counts as the partner's own
    /// gains until the ramp ends, even if the partner stops listing it once started).
    ramp: Option<Ramp>,
}

impl PartnerRecord {
    /// Keeps `state` as the latest, the one it replaces among the earlier ones.
    fn receive(&mut self, state: PartnerView) {
        if let Some(old) = self.state.replace(state) {
            self.earlier.push_back(old);
            if self.earlier.len() > RECENT_STATES {
                self.earlier.pop_front();
            }
        }
    }

    /// Its kept states, oldest first.
    fn states(&self) -> impl DoubleEndedIterator<Item = &PartnerView> {
        self.earlier.iter().chain(self.state.as_ref())
    }

    /// Its newest state stamped at or before `t` (s), else its oldest kept.
    fn state_at(&self, t: f64) -> Option<&PartnerView> {
        self.states()
            .rev()
            .find(|v| v.header.stamp <= t + 1e-9)
            .or_else(|| self.states().next())
    }

    fn kind(&self) -> Option<PartnerKind> {
        self.state
            .as_ref()
            .map(|s| s.kind)
            .or(self.config.as_ref().map(|c| c.kind))
    }
}

/// Start and duration of the ramp the next plan's commands get.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Timing {
    Announced {
        start: f64,
        duration: f64,
    },
    Unannounced,
    Human,
    /// A re-plan at the current configuration once a compensation has settled.
    Reevaluation,
}

impl Timing {
    /// The shape of the ramp a plan's commands get (docs/decisions.md §Torque rate). A
    /// change nobody announced (a step, or a plan that cannot wait) is answered by the
    /// shortest ramp the torque-rate budget allows, a linear one (1/1.875 of the
    /// smoothstep's length; the reference step moved the load 3.60 % of its uncompensated
    /// excursion with the smoothstep, 2.55 % with it). A ramp a partner follows — an own
    /// ramp announced or under way, a person's estimate, a re-evaluation — stays a
    /// smoothstep: an own ramp is one, and joined `command_lead` late it has barely begun.
    fn ramp_shape(timing: Option<Timing>) -> dyad_control::RampShape {
        match timing {
            Some(Timing::Unannounced) | None => dyad_control::RampShape::Linear,
            Some(Timing::Announced { .. } | Timing::Human | Timing::Reevaluation) => {
                dyad_control::RampShape::Smooth
            }
        }
    }
}

/// Longest wait for a consistent snapshot before an unhurried plan (s, the partners'
/// clock): two state periods at 100 Hz.
const SNAPSHOT_WAIT: f64 = 0.02;

/// States kept per partner before its latest (0.32 s at 100 Hz): enough to find each
/// partner's state of a snapshot's instant when another's came up to the wait later.
const RECENT_STATES: usize = 32;

/// Ramp of a re-evaluation's commands (s): slow, since nothing urgent changed.
pub const REEVALUATION_RAMP: f64 = 0.2;

/// The policy the coordinator decides by, its wrench box and lost-robot rule: one type
/// (`dyad_policy`), which the daemon's config and the scenarios embed.
pub use dyad_policy::{LostRobot, Policy, WrenchBox};

/// `PartnerConfig.weight` is relative ("larger = changed less"); dyad-team's weight is
/// an absolute penalty (kg²) traded against the stiffness deficit. Scaled by this, the
/// weights only choose among the gain changes that close the deficit (to ~1e-10
/// relative) instead of leaving part of it open, as the scenario runner (weight 0) does.
const WEIGHT_SCALE: f64 = 1e-12;

/// Most partners tracked: a team status lists at most this many (proto's list bound).
const MAX_PARTNERS: usize = 64;

/// When a starting coordinator begins to plan: once `grace` (s) has passed and every
/// expected partner was heard, or `cap` (s) after the grace without the silent ones
/// (said in the log). Time is an input: the daemon gives its wall time since start.
#[derive(Clone, Debug)]
pub struct StartGate {
    grace: f64,
    cap: f64,
    planning: bool,
    waiting_logged: bool,
}

impl StartGate {
    pub fn new(grace: f64, cap: f64) -> Self {
        Self {
            grace,
            cap,
            planning: false,
            waiting_logged: false,
        }
    }

    /// Whether planning was enabled.
    pub fn planning(&self) -> bool {
        self.planning
    }

    /// At `elapsed` (s) since the start: enables planning on `c` when due, with what that
    /// plans.
    pub fn poll(&mut self, elapsed: f64, c: &mut Coordinator) -> Option<Outputs> {
        if self.planning || elapsed < self.grace {
            return None;
        }
        let all = c.heard_expected();
        if all || elapsed >= self.grace + self.cap {
            if !all {
                tracing::warn!(missing = ?c.missing_expected(), "expected partners still silent: planning without them");
            }
            self.planning = true;
            return Some(c.enable_planning());
        }
        if !self.waiting_logged {
            self.waiting_logged = true;
            tracing::info!(missing = ?c.missing_expected(), "grace over, waiting for expected partners");
        }
        None
    }
}

pub struct Coordinator {
    cfg: Policy,
    id: Id,
    model: TeamModel,
    expected: Vec<Id>,
    reference_wrench: Vector6<f64>,
    wrench_box: Option<BoxBounds>,
    pub epoch: u64,
    partners: BTreeMap<Id, PartnerRecord>,
    /// The coordinator's clock (s, on the partners' clock): the latest of the partners'
    /// stamps and the trusted clock, capped near the second latest ([`Coordinator::clock`]).
    now: f64,
    /// The clock no partner sets: the simulator's time (from its status, which only the
    /// simulator may publish). Without a simulator the partners' stamps are the only
    /// clock (their stamps may be on any common clock, not necessarily this host's).
    trusted: Option<f64>,
    /// Per partner, the latest stamp it has sent on its own key, admitted or not: what
    /// the others' stamps are checked against for `from_future`. When the whole team's
    /// clock jumps (the coordinator stalled, a simulator ran ahead), each partner's new
    /// stamps are ahead of the others' last admitted ones; checked against the others'
    /// claims they are admitted again, while a single sender still cannot vouch for
    /// itself.
    claimed: BTreeMap<Id, f64>,
    /// When the last plan was made (for `min_replan_interval`).
    last_plan: Option<f64>,
    /// When the next re-evaluation is due (`reevaluate_after`).
    reevaluate_at: Option<f64>,
    /// Per partner, when its last commands were sent (for `max_commands_per_s`).
    sent_at: BTreeMap<String, std::collections::VecDeque<f64>>,
    planning: bool,
    /// A re-plan is due (something changed); with the ramp timing it calls for.
    pending: Option<Option<Timing>>,
    /// An unhurried plan (an announced ramp, a human's estimate) waits until every live
    /// partner's state is at least this new (s), at most [`SNAPSHOT_WAIT`] — so it is made
    /// from one instant of the whole team, whatever order the states arrived in.
    snapshot: Option<f64>,
    /// The partner state that made the pending plan due (its sender and `header.seq`):
    /// reported with the compensation, so a listener can time the answer to it.
    cause: Option<(String, u64)>,
    /// The stamp of the newest partner state that made the pending plan due (s): an
    /// unannounced change is answered `command_lead` from it, as offline, not from a
    /// clock the simulator's status may have moved past it meanwhile.
    trigger_stamp: Option<f64>,
    next_command_id: u64,
    last_sent: BTreeMap<String, Matrix6<f64>>,
    /// Per target, the last command sent that its states do not yet name applied, and
    /// when it takes effect (s, partners' clock: its ramp start, or the plan's now if
    /// that was later); [`NOT_APPLIED_AFTER`] past that it counts as not applied.
    awaiting: BTreeMap<String, (dyad_proto::CommandRef, f64)>,
    /// Per target, the commands sent again in a row because its states never named
    /// them applied ([`RESEND_LIMIT`]).
    resent: BTreeMap<String, u32>,
    planned_own: BTreeMap<Id, Matrix6<f64>>,
    planned_human: BTreeMap<Id, Matrix3<f64>>,
    weakened: Vec<String>,
    compensation: CompensationStatus,
    alarms: Vec<Alarm>,
    events_hdr: HeaderSource,
    status_hdr: HeaderSource,
    gains_hdr: BTreeMap<Id, HeaderSource>,
    pub commands_sent: u64,
    pub compensations: u64,
    pub alarms_raised: u64,
}

/// How long after a command's ramp start (s, partners' clock) the target's states may
/// go on naming an older command before it counts as not applied — refused (`stale`,
/// `not_a_spring`, out of bounds: the partner's `rejected` tally says which) or lost —
/// and the plan is sent again: ten 100 Hz states.
pub const NOT_APPLIED_AFTER: f64 = 0.1;

/// Commands sent again in a row to one target whose states never name them applied;
/// then the coordinator waits for the plan to change.
pub const RESEND_LIMIT: u32 = 3;

/// ‖a − b‖_F > tol · ‖b‖_F (and a non-zero difference when b = 0).
fn differs<const R: usize, const C: usize>(
    a: &nalgebra::SMatrix<f64, R, C>,
    b: &nalgebra::SMatrix<f64, R, C>,
    tol: f64,
) -> bool {
    let d = (a - b).norm();
    d > tol * b.norm() && d > 0.0
}

fn diagonal(m: &Matrix6<f64>) -> Vec<f64> {
    m.diagonal()
        .iter()
        .map(|x| (x * 1e3).round() / 1e3)
        .collect()
}

impl Coordinator {
    /// The coordinator `id` of a team whose `expected` partners it waits for before the
    /// first plan, deciding by `policy`; `epoch` goes into its commands and status.
    pub fn new(id: Id, expected: Vec<Id>, policy: Policy, epoch: u64) -> Coordinator {
        let cfg = policy;
        let w = cfg.reference_wrench;
        let wrench_box = cfg.wrench_box.as_ref().and_then(|b| {
            BoxBounds::new(
                DVector::from_column_slice(&b.lo),
                DVector::from_column_slice(&b.hi),
            )
            .map_err(|e| tracing::warn!(error = %e, "no polytope: bad wrench box"))
            .ok()
        });
        Coordinator {
            model: cfg.model,
            expected,
            reference_wrench: Vector6::from_column_slice(&w),
            wrench_box,
            epoch,
            partners: BTreeMap::new(),
            now: 0.0,
            trusted: None,
            claimed: BTreeMap::new(),
            last_plan: None,
            reevaluate_at: None,
            sent_at: BTreeMap::new(),
            planning: false,
            pending: None,
            snapshot: None,
            cause: None,
            trigger_stamp: None,
            next_command_id: 1,
            last_sent: BTreeMap::new(),
            awaiting: BTreeMap::new(),
            resent: BTreeMap::new(),
            planned_own: BTreeMap::new(),
            planned_human: BTreeMap::new(),
            weakened: vec![],
            compensation: CompensationStatus::default(),
            alarms: vec![],
            events_hdr: HeaderSource::new(id.clone()),
            status_hdr: HeaderSource::new(id.clone()),
            gains_hdr: BTreeMap::new(),
            id,
            cfg,
            commands_sent: 0,
            compensations: 0,
            alarms_raised: 0,
        }
    }

    /// Whether every expected partner has published a state.
    pub fn heard_expected(&self) -> bool {
        self.expected
            .iter()
            .all(|p| self.partners.get(p).is_some_and(|r| r.state.is_some()))
    }

    /// Robots that run a gain command of another epoch away from their own gains (what a
    /// restarted coordinator inherits).
    pub fn inherited_compensation(&self) -> Vec<String> {
        self.partners
            .iter()
            .filter(|(_, r)| {
                let Some(st) = &r.state else { return false };
                let other_epoch = st
                    .applied_command
                    .as_ref()
                    .is_some_and(|c| c.epoch != self.epoch);
                let away = match (&st.kp, &st.own_kp) {
                    (Some(kp), Some(own)) => differs(kp, own, self.cfg.gain_tolerance),
                    _ => false,
                };
                other_epoch && away
            })
            .map(|(id, _)| id.to_string())
            .collect()
    }

    /// Missing expected partners (for logs).
    pub fn missing_expected(&self) -> Vec<String> {
        self.expected
            .iter()
            .filter(|p| self.partners.get(*p).is_none_or(|r| r.state.is_none()))
            .map(|p| p.to_string())
            .collect()
    }

    /// Refuses a state of `id` older than `stale_after` before now, or stamped more than
    /// `future_tolerance` ahead of the latest clock reading it did not make itself (the
    /// other partners' claims and the trusted clock), or of a partner beyond the most a
    /// team status can list. Its stamp counts as `id`'s claim either way.
    pub fn admit_state(&mut self, id: &Id, stamp: f64) -> Result<(), dyad_proto::Rejection> {
        if !self.partners.contains_key(id) && self.partners.len() >= MAX_PARTNERS {
            return Err(dyad_proto::Rejection::new(
                dyad_proto::RejectReason::OutOfBounds,
                format!(
                    "{id} would be partner {} (at most {MAX_PARTNERS})",
                    MAX_PARTNERS + 1
                ),
            ));
        }
        if stamp.is_finite() && (self.claimed.len() < MAX_PARTNERS || self.claimed.contains_key(id))
        {
            let c = self.claimed.entry(id.clone()).or_insert(stamp);
            *c = c.max(stamp);
        }
        dyad_proto::check_fresh_with(stamp, self.now, self.cfg.stale_after, f64::INFINITY)?;
        let others = self
            .claimed
            .iter()
            .filter(|(other, _)| *other != id)
            .map(|(_, c)| *c)
            .chain(self.trusted)
            .reduce(f64::max);
        match others {
            Some(reference) => dyad_proto::check_fresh_with(
                stamp,
                reference,
                f64::INFINITY,
                self.cfg.future_tolerance,
            ),
            // The only clock there is: it can only be wrong about itself.
            None => Ok(()),
        }
    }

    /// The latest clock reading — each partner's latest stamp and the trusted clock are
    /// voters — but never more than half a `stale_after` ahead of the second latest: one
    /// sender (a partner whose software misbehaves, or a forger) cannot push the clock so
    /// far that every genuine state looks stale, while genuine stamps, which agree to
    /// within a state period, advance it at once.
    fn clock(&self) -> Option<f64> {
        let mut voters: Vec<f64> = self
            .partners
            .values()
            .filter_map(|r| r.last_stamp)
            .chain(self.trusted)
            .collect();
        voters.sort_by(|a, b| b.total_cmp(a));
        match voters.as_slice() {
            [] => None,
            [only] => Some(*only),
            [first, second, ..] => Some(first.min(second + 0.5 * self.cfg.stale_after)),
        }
    }

    fn update_clock(&mut self) {
        if let Some(t) = self.clock() {
            self.now = t;
        }
    }

    /// The coordinator's clock (s, the partners' clock).
    pub fn now(&self) -> f64 {
        self.now
    }

    /// How far it has decided (s, the partners' clock; the `heard` of its `TeamClock`):
    /// the oldest of its partners' newest states, every one of which it has planned for,
    /// and no further than the start of a command one of them has not yet named applied;
    /// `None` before every expected partner has sent a state. A lock-step world follows
    /// it, so it waits for the whole team; each rule mends a failure of the reference
    /// step seen in `dyad demo --lockstep` (2026-12-24, docs/decisions.md §Real-time
    /// priority):
    ///
    /// - a command's start: a world at 8–10× ran 0.56 s of sim time past a
    ///   compensation's start while an agent took 18–36 ms of wall time to apply it (the
    ///   load sagged 1.92 mm);
    /// - a robot counts while it is alive, however late its states (a person's estimate,
    ///   made in wall time, only while fresh): dropped once stale, a robot whose team side
    ///   had fallen 0.3 s behind was left behind for good (785 µm). One that falls silent
    ///   stops the clock, which the simulator gives up on after 0.2 s;
    /// - the expected partners: until they are heard the world steps in real time.
    pub fn heard(&self) -> Option<f64> {
        if !self.heard_expected() {
            return None;
        }
        // Fresh partners, and alive robots however late.
        let counted = || {
            self.partners.iter().filter(|(_, r)| {
                !self.is_stale(r) || (r.alive && r.kind() == Some(PartnerKind::Robot))
            })
        };
        let decided = counted()
            .filter_map(|(_, r)| r.last_stamp)
            .min_by(f64::total_cmp)?;
        let unapplied = counted()
            .filter_map(|(id, _)| self.awaiting.get(id.as_str()).map(|(_, start)| *start))
            .min_by(f64::total_cmp);
        Some(unapplied.map_or(decided, |start| decided.min(start)))
    }

    /// The `flooding` event for a key whose messages are dropped over their budget.
    pub fn flooding(&mut self, key: &str, dropped: u64, rate: f64) -> Event {
        tracing::warn!(
            key,
            dropped,
            budget_per_s = rate,
            "flooding: dropping messages unread"
        );
        let mut e = self.event(
            EventKind::Flooding,
            None,
            format!("{key} is over its budget of {rate} messages/s: {dropped} dropped unread"),
        );
        e.data = Some(serde_json::json!({ "key": key, "dropped": dropped, "budget_per_s": rate }));
        e
    }

    /// The simulator's time (s) from its status.
    pub fn on_sim_time(&mut self, t: f64) {
        if t.is_finite() && self.trusted.is_none_or(|old| t > old) {
            self.trusted = Some(t);
            self.update_clock();
        }
    }

    fn event(&mut self, kind: EventKind, partner: Option<&str>, message: String) -> Event {
        Event {
            header: self.events_hdr.next(self.now),
            kind,
            partner: partner.map(str::to_string),
            message,
            data: None,
        }
    }

    fn raise(&mut self, kind: AlarmKind, partner: Option<&Id>, message: String) -> Option<Event> {
        let p = partner.map(|p| p.to_string());
        if self.alarms.iter().any(|a| a.kind == kind && a.partner == p) {
            return None;
        }
        tracing::warn!(kind = ?kind, partner = ?p, %message, "alarm");
        self.alarms.push(Alarm {
            kind,
            partner: p.clone(),
            message: message.clone(),
            since: self.now,
        });
        self.alarms_raised += 1;
        let mut e = self.event(EventKind::Alarm, p.as_deref(), message);
        e.data = Some(serde_json::json!({ "alarm": kind }));
        Some(e)
    }

    fn clear(&mut self, kind: AlarmKind, partner: Option<&Id>) -> Option<Event> {
        let p = partner.map(|p| p.to_string());
        let before = self.alarms.len();
        self.alarms.retain(|a| !(a.kind == kind && a.partner == p));
        if self.alarms.len() == before {
            return None;
        }
        tracing::info!(kind = ?kind, partner = ?p, "alarm cleared");
        let mut e = self.event(
            EventKind::AlarmCleared,
            p.as_deref(),
            format!("{kind:?} cleared"),
        );
        e.data = Some(serde_json::json!({ "alarm": kind }));
        Some(e)
    }
}

/// A robot's own gains for planning: the target of the announced ramp in progress or
/// ahead, else `own_kp` (or `kp`); with the ramp's (start, duration) when announced.
/// Own gains, and the (start, duration) of the announced ramp that leads to them.
type OwnGains = (Matrix6<f64>, Option<(f64, f64)>);

/// How often a trigger history changed direction.
fn reversals(triggers: &std::collections::VecDeque<(f64, f64)>) -> usize {
    triggers
        .iter()
        .zip(triggers.iter().skip(1))
        .filter(|((_, a), (_, b))| a * b < 0.0)
        .count()
}

/// What a robot's energy tank can pay a plan, counted from its own gains `own` (the plan's
/// origin): the tank pays from the gains applied now, so its budget grows by what
/// stepping back from them to `own` would return, ½ eᵀ Λ (K_applied − K_own) e.
fn tank_budget(st: &PartnerView, lambda: &Matrix6<f64>, own: &Matrix6<f64>) -> Option<TankBudget> {
    let tank = st.tank.as_ref()?;
    let e = st.pose_error?;
    let applied = st.kp.unwrap_or(*own);
    let returned = 0.5 * e.dot(&(lambda * (applied - own) * e));
    Some(TankBudget {
        pose_error: e,
        budget: (tank.budget() + returned).max(0.0),
    })
}

/// A robot's own gains in `st` (the target of an announced ramp of `rec` until it ends),
/// and that ramp's (start, duration).
fn effective_own(rec: &PartnerRecord, st: &PartnerView) -> Option<OwnGains> {
    if let Some(r) = &rec.ramp {
        return Some((r.target_kp, Some((r.start, r.duration))));
    }
    Some((st.own_kp.or(st.kp)?, None))
}

#[cfg(test)]
mod tests;
