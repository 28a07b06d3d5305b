//! The coordinator's state machine, without I/O: it takes partner states, liveliness
//! changes and clock ticks, and says which gain commands, events and status to publish.
//! The coordinator daemon and the offline runner both drive it. The plans themselves
//! (who weakened, which gains compensate) are `dyad_team`'s.

use std::collections::{BTreeMap, BTreeSet};

use dyad_deviation::{BoxBounds, Envelope, Partner, Team};
use dyad_proto::{
    Alarm, AlarmKind, CompensationStatus, Event, EventKind, FromWire, GainCommand, HeaderSource,
    Id, PartnerConfig, PartnerKind, PartnerState, PartnerSummary, PlannedRamp, PolytopeSummary,
    PredictionModel, TeamStatus, ToWire,
};
use dyad_team::{HumanPartner, RobotPartner, TankBudget, TeamModel, TeamState};

use crate::torque_rate::{TORQUE_RATE_SHARE, TorqueRateRamp};
use nalgebra::{DVector, Matrix3, Matrix6, Vector3, Vector6};

/// What the daemon must publish after an input.
#[derive(Debug, Default)]
pub struct Outputs {
    pub commands: Vec<GainCommand>,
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
    state: Option<PartnerState>,
    last_stamp: Option<f64>,
    /// Recent triggers: (time, direction of the stiffness change, +1 or −1).
    triggers: std::collections::VecDeque<(f64, f64)>,
    /// Since when its input has been flapping (held, not followed).
    flapping_since: Option<f64>,
    alive: bool,
    config: Option<PartnerConfig>,
    /// The announced ramp being compensated (its target counts as the partner's own
    /// gains until the ramp ends, even if the partner stops listing it once started).
    ramp: Option<PlannedRamp>,
}

impl PartnerRecord {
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

/// Longest wait for a consistent snapshot before an unhurried plan (s, the partners'
/// clock): two state periods at 100 Hz.
const SNAPSHOT_WAIT: f64 = 0.02;

/// Ramp of a re-evaluation's commands (s): slow, since nothing urgent changed.
pub const REEVALUATION_RAMP: f64 = 0.2;

/// The wrench box of the deviation polytope (world axes at o, `[f; m]`, N and N·m).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WrenchBox {
    pub lo: [f64; 6],
    pub hi: [f64; 6],
}

/// What the plan counts for a robot partner that is lost (its liveliness token gone) or
/// silent (its last state older than `stale_after`): docs/decisions.md §Lost partners.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LostRobot {
    /// Its last state stays in the team: an arm whose control link is cut keeps what it
    /// held (a Franka brakes; an agent in its safe hold holds its gains).
    #[default]
    Hold,
    /// It counts as having lost its stiffness (own gains zero, never a compensator): the
    /// others compensate, until it is heard again. For arms that go limp when cut off.
    Compensate,
}

/// How the coordinator decides: the daemon reads it from its config file
/// (`dyad_coordinator::CoordinatorConfig::policy`), the offline runner from the
/// scenario's `[compensation]`. Times are on the partners' clock (sim time when
/// simulated).
#[derive(Clone, Debug, PartialEq)]
pub struct Policy {
    /// Team model of the plan.
    pub model: TeamModel,
    /// Reference wrench W_o at o for predictions (world axes, N and N·m).
    pub reference_wrench: [f64; 6],
    /// Wrench box of the deviation polytope in the status (absent: no polytope).
    pub wrench_box: Option<WrenchBox>,
    /// A partner whose last stamp lags "now" by more than this is stale (s).
    pub stale_after: f64,
    /// Relative change of a partner's stiffness (human estimate, or robot own gains)
    /// since the last plan that triggers a re-plan.
    pub dead_band: f64,
    /// Relative (Frobenius) change of a compensator's gains below which no command is sent.
    pub gain_tolerance: f64,
    /// Ramp of a command compensating an unannounced robot change (s).
    pub unannounced_ramp: f64,
    /// Ramp of a command following a human's stiffness estimate (s).
    pub human_ramp: f64,
    /// How far after the state that caused it a command compensating an unannounced
    /// change starts its ramp (s): every compensator switches at the same instant, and a
    /// command that arrives within the lead takes effect at a time fixed by the plan, not
    /// by the network (0: at once, as soon as it arrives).
    pub command_lead: f64,
    /// Send gain commands; `false` is monitor-only.
    pub compensate: bool,
    /// How far a state may be stamped ahead of the others' claims and the trusted clock (s).
    pub future_tolerance: f64,
    /// Shortest time between two plans (s).
    pub min_replan_interval: f64,
    /// Most gain commands to one partner in any second.
    pub max_commands_per_s: u32,
    /// Flapping: `flap_reversals` changes of direction within `flap_window` (s).
    pub flap_window: f64,
    pub flap_reversals: u32,
    /// Re-plan at the current configuration (apparent masses, grasp points) this long
    /// after a compensation's ramp ended (s; `None`: plans follow changes only).
    pub reevaluate_after: Option<f64>,
    /// Bound on every component of every partner's predicted internal wrench after a plan
    /// (docs/team-model.md §Internal wrench; `None`, the default: unbounded).
    pub internal_wrench_max: Option<dyad_deviation::InternalWrenchBound>,
    /// A lost or silent robot: held in the plan (the default) or compensated for.
    pub lost_robot: LostRobot,
}

impl Default for Policy {
    fn default() -> Policy {
        Policy {
            model: TeamModel::Full,
            reference_wrench: [0.0, 0.0, -19.62, 0.0, 0.0, 0.0],
            wrench_box: None,
            stale_after: 0.1,
            dead_band: 0.01,
            gain_tolerance: 1e-3,
            unannounced_ramp: 0.0,
            human_ramp: 0.01,
            command_lead: 0.0,
            compensate: true,
            future_tolerance: 1.0,
            min_replan_interval: 0.001,
            max_commands_per_s: 50,
            flap_window: 1.0,
            flap_reversals: 6,
            reevaluate_after: None,
            internal_wrench_max: None,
            lost_robot: LostRobot::Hold,
        }
    }
}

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
                    (Some(kp), Some(own)) => differs(
                        &Matrix6::from_wire(kp),
                        &Matrix6::from_wire(own),
                        self.cfg.gain_tolerance,
                    ),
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

    fn request_plan(&mut self, timing: Option<Timing>) {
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

    /// A validated, fresh partner state from `id` (the key's id).
    pub fn on_state(&mut self, id: Id, state: PartnerState) -> Outputs {
        let stamp = state.header.stamp;
        self.partners.entry(id.clone()).or_default().last_stamp = Some(stamp);
        self.update_clock();
        let now = self.now;
        let dead_band = self.cfg.dead_band;
        let rec = self.partners.entry(id.clone()).or_default();
        let first = rec.state.is_none();
        // Announced ramps: the first one that has not ended is what the partner's own
        // gains are heading to.
        if let Some(r) = state
            .planned_ramps
            .iter()
            .find(|r| r.start + r.duration > now)
        {
            if rec.ramp.as_ref() != Some(r) {
                tracing::info!(partner = %id, start = r.start, duration = r.duration, reason = %r.reason, "ramp announced");
            }
            rec.ramp = Some(r.clone());
        } else if rec
            .ramp
            .as_ref()
            .is_some_and(|r| r.start + r.duration <= now)
        {
            rec.ramp = None;
        }
        let kind = state.kind;
        let seq = state.header.seq;
        rec.state = Some(state);
        let mut timing = None;
        let mut trigger = first;
        // Which way the stiffness moved since the last plan (+1 stiffer, −1 weaker).
        let mut direction = 0.0;
        match kind {
            PartnerKind::Robot => {
                if let Some((own, announced)) = effective_own(rec) {
                    let planned = self.planned_own.get(&id);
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
                        timing = announced
                            .map(|(start, duration)| Timing::Announced { start, duration });
                    }
                }
            }
            PartnerKind::Human => {
                if let Some((k, nominal)) = human_estimate(rec) {
                    let planned = self.planned_human.get(&id);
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
                Some(Timing::Announced { .. } | Timing::Human) => {
                    Some(self.snapshot.map_or(stamp, |s| s.max(stamp)))
                }
                // Urgent: from what there is.
                _ => None,
            };
            self.request_plan(timing);
        }
        out.merge(self.unflap());
        out.merge(self.maybe_plan());
        out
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

    fn is_stale(&self, r: &PartnerRecord) -> bool {
        !r.alive
            || r.last_stamp
                .is_none_or(|s| self.now - s > self.cfg.stale_after)
    }

    /// The team as dyad-team sees it, with the robots' own gains as they will be once
    /// their announced ramps end.
    fn team_state(&self) -> Option<TeamState> {
        let mut robots = Vec::new();
        let mut humans = Vec::new();
        for (id, rec) in &self.partners {
            let Some(st) = &rec.state else { continue };
            match st.kind {
                PartnerKind::Robot => {
                    let Some(lambda) = &st.apparent_mass else {
                        tracing::warn!(partner = %id, "robot state without apparent_mass: left out of the plan");
                        continue;
                    };
                    let Some((own, _)) = effective_own(rec) else {
                        tracing::warn!(partner = %id, "robot state without own_kp or kp: left out of the plan");
                        continue;
                    };
                    // Lost or silent, and compensated for: it holds nothing (§Lost partners).
                    let gone = self.cfg.lost_robot == LostRobot::Compensate && self.is_stale(rec);
                    let own = if gone { Matrix6::zeros() } else { own };
                    let nominal = st
                        .nominal_kp
                        .as_ref()
                        .map(Matrix6::from_wire)
                        .unwrap_or(own);
                    let bounds = match &st.envelope {
                        Some(env) => {
                            let env = Envelope::from_wire(env);
                            env.validate().map(|_| env).unwrap_or_else(|e| {
                                tracing::warn!(partner = %id, error = %e, "unusable envelope: planning unbounded");
                                Envelope::unbounded()
                            })
                        }
                        None => Envelope::unbounded(),
                    };
                    let (compensates, weight) = rec
                        .config
                        .as_ref()
                        .map(|c| (c.compensates, c.weight))
                        .unwrap_or((true, 1.0));
                    // A robot in its safe hold refuses every command: not a compensator.
                    let compensates = compensates && !st.safe_hold && !gone;
                    let weight = weight * WEIGHT_SCALE;
                    let lambda = Matrix6::from_wire(lambda);
                    let tank = tank_budget(st, &lambda, &own);
                    robots.push(RobotPartner {
                        name: id.to_string(),
                        apparent_mass: lambda,
                        base_rotation: Matrix3::from_wire(&st.base_rotation),
                        grasp_point: Vector3::from_wire(&st.grasp_point),
                        own_kp: own,
                        nominal_kp: nominal,
                        bounds,
                        weight,
                        compensates,
                        tank,
                    });
                }
                PartnerKind::Human => {
                    if let Some((k, nominal)) = human_estimate(rec) {
                        humans.push(HumanPartner {
                            name: id.to_string(),
                            grasp_point: Vector3::from_wire(&st.grasp_point),
                            stiffness: k,
                            nominal_stiffness: nominal,
                        });
                    }
                }
            }
        }
        let points: Vec<Vector3<f64>> = if robots.is_empty() {
            humans.iter().map(|h| h.grasp_point).collect()
        } else {
            robots.iter().map(|r| r.grasp_point).collect()
        };
        if points.is_empty() {
            return None;
        }
        let reference_point = points.iter().sum::<Vector3<f64>>() / points.len() as f64;
        Some(TeamState {
            robots,
            humans,
            reference_point,
        })
    }

    fn maybe_plan(&mut self) -> Outputs {
        if !self.planning {
            return Outputs::default();
        }
        if self.reevaluate_at.is_some_and(|t| self.now + 1e-9 >= t) {
            self.reevaluate_at = None;
            self.request_plan(Some(Timing::Reevaluation));
        }
        if self.pending.is_none()
            || self
                .last_plan
                .is_some_and(|t| self.now - t < self.cfg.min_replan_interval)
        {
            // Too soon after the last plan: the next state or tick plans from the latest.
            return Outputs::default();
        }
        if let Some(s) = self.snapshot
            && self.now < s + SNAPSHOT_WAIT
            && self.partners.values().any(|r| {
                r.state.is_some() && !self.is_stale(r) && r.last_stamp.is_some_and(|t| t < s - 1e-9)
            })
        {
            return Outputs::default();
        }
        let snapshot = self.snapshot.take();
        let Some(timing) = self.pending.take() else {
            return Outputs::default();
        };
        self.last_plan = Some(self.now);
        let trigger = self.trigger_stamp.take();
        let out = self.plan(timing, snapshot, trigger);
        self.cause = None;
        out
    }

    /// Plans for the team as it is; `snapshot`: the stamp of the newest state that asked
    /// for an unhurried plan; `trigger`: of the newest that asked for any.
    fn plan(
        &mut self,
        timing: Option<Timing>,
        snapshot: Option<f64>,
        trigger: Option<f64>,
    ) -> Outputs {
        let mut out = Outputs {
            status_changed: true,
            ..Outputs::default()
        };
        let Some(team) = self.team_state() else {
            return out;
        };
        let Some(plan) = self.make_plan(&team) else {
            return out;
        };
        self.remember_planned(&team);
        let (start, duration, why) = self.ramp_timing(timing, snapshot, trigger);
        // Long enough for every commanded partner's torque-rate limit at its load.
        let torque_rate = self.torque_rate_ramp(&plan);
        let duration = torque_rate.as_ref().map_or(duration, |(robot, r)| {
            if r.duration > duration {
                tracing::info!(robot = %robot, joint = r.joint + 1, torque_change = r.torque_change, from = duration, to = r.duration, "ramp lengthened for the torque-rate limit");
            }
            duration.max(r.duration)
        });
        let ramp = (start.max(0.0), duration);
        out.events.extend(self.weakening_events(&plan, why));
        let reason = if plan.weakened.is_empty() {
            format!("relax to nominal ({why})")
        } else {
            format!("compensate {} ({why})", plan.weakened.join(", "))
        };
        let (commands, compensators, deferred) = self.commands(&plan, &team, ramp, &reason);
        out.commands = commands;
        if deferred {
            self.request_plan(timing);
        }
        if !out.commands.is_empty() {
            if let Some(after) = self.cfg.reevaluate_after
                && timing != Some(Timing::Reevaluation)
            {
                self.reevaluate_at = Some(ramp.0 + ramp.1 + after);
            }
            let mut e = self.compensation_event(&plan, &out.commands, &reason, ramp);
            if let (Some(data), Some((robot, r))) = (e.data.as_mut(), torque_rate) {
                data["torque_rate_ramp"] = serde_json::json!({
                    "robot": robot,
                    "joint": r.joint + 1,
                    "torque_change": r.torque_change,
                    "min_duration": r.duration,
                });
            }
            out.events.push(e);
        }
        out.events.extend(self.record_plan(&plan, compensators));
        out
    }

    /// The plan for `team` (monitor-only: one that commands nothing and reports the
    /// deficit left open); `None`, logged, when there is none.
    fn make_plan(&self, team: &TeamState) -> Option<dyad_team::Plan> {
        // Monitor-only: the same bookkeeping, events and status, from a plan that commands
        // nothing and reports the deficit left open.
        let planned = if self.cfg.compensate {
            team.plan_bounded(
                self.model,
                Some(&self.reference_wrench),
                self.cfg.internal_wrench_max,
            )
        } else {
            team.monitor(Some(&self.reference_wrench))
        };
        planned
            .map_err(|e| tracing::warn!(error = %e, "no compensation plan"))
            .ok()
    }

    /// What the plan was made for, so the dead band is measured from here.
    fn remember_planned(&mut self, team: &TeamState) {
        for r in &team.robots {
            if let Ok(id) = Id::new(r.name.clone()) {
                self.planned_own.insert(id, r.own_kp);
            }
        }
        for h in &team.humans {
            if let Ok(id) = Id::new(h.name.clone()) {
                self.planned_human.insert(id, h.stiffness);
            }
        }
    }

    /// The partner whose torque-rate limit needs the longest ramp to its planned gains
    /// (at [`TORQUE_RATE_SHARE`] of the limit, at its present load), and that ramp.
    fn torque_rate_ramp(&self, plan: &dyad_team::Plan) -> Option<(String, TorqueRateRamp)> {
        plan.commands
            .iter()
            .filter_map(|c| {
                let id = Id::new(c.robot.clone()).ok()?;
                let state = self.partners.get(&id)?.state.as_ref()?;
                let r = crate::torque_rate::min_ramp(state, &c.kp, TORQUE_RATE_SHARE)?;
                Some((c.robot.clone(), r))
            })
            .max_by(|a, b| a.1.duration.total_cmp(&b.1.duration))
    }

    /// Start (s), duration (s) and cause of the ramp a plan's commands get.
    fn ramp_timing(
        &self,
        timing: Option<Timing>,
        snapshot: Option<f64>,
        trigger: Option<f64>,
    ) -> (f64, f64, &'static str) {
        // `command_lead` from a state's stamp, or from now when that time has passed.
        let lead_from = |stamp: Option<f64>| {
            stamp
                .map(|s| s + self.cfg.command_lead)
                .filter(|start| *start >= self.now)
                .unwrap_or(self.now + self.cfg.command_lead)
        };
        match timing {
            // A ramp already under way (or about to be) is joined `command_lead` from the
            // causing state's stamp (from now once that has passed) and ends with it.
            Some(Timing::Announced { start, duration }) => {
                let lead = lead_from(trigger);
                if start >= lead {
                    // Not begun: exactly the partner's ramp (no rounding of start + d − start).
                    return (start, duration, "announced ramp");
                }
                let duration = (start + duration - lead).max(0.0);
                (lead, duration, "announced ramp")
            }
            // `command_lead` from the estimate's stamp, not from when it was planned for:
            // the estimate comes from a process outside the control loop, and in
            // lock-step the arms' clock runs ahead of it by however long it took to
            // arrive, so the plan's "now" is a time the machine's load decides. From the
            // plan's now only when the stamp's lead has passed already (real time).
            Some(Timing::Human) => (
                lead_from(snapshot),
                self.cfg.human_ramp,
                "human stiffness estimate",
            ),
            // From the causing state's stamp, for the same reason.
            Some(Timing::Unannounced) | None => (
                lead_from(trigger),
                self.cfg.unannounced_ramp,
                "unannounced change",
            ),
            Some(Timing::Reevaluation) => (
                self.now + self.cfg.command_lead,
                REEVALUATION_RAMP,
                "re-evaluation at the current configuration",
            ),
        }
    }

    /// `weakening` and `recovery` events for the change in the set of weak partners.
    fn weakening_events(&mut self, plan: &dyad_team::Plan, why: &str) -> Vec<Event> {
        let mut events = Vec::new();
        let old: BTreeSet<String> = self.weakened.iter().cloned().collect();
        let new: BTreeSet<String> = plan.weakened.iter().cloned().collect();
        for w in new.difference(&old) {
            let e = self.event(
                EventKind::Weakening,
                Some(w),
                format!("{w} weakened ({why})"),
            );
            events.push(e);
        }
        for r in old.difference(&new) {
            let e = self.event(
                EventKind::Recovery,
                Some(r),
                format!("{r} is back to full strength"),
            );
            events.push(e);
        }
        self.weakened = plan.weakened.clone();

        events
    }

    /// The plan's commands that go out now, with `ramp` (start, duration) and `reason`;
    /// the compensators (commanded away from their own gains); whether one waits for the
    /// rate cap.
    fn commands(
        &mut self,
        plan: &dyad_team::Plan,
        team: &TeamState,
        (ramp_start, ramp_duration): (f64, f64),
        reason: &str,
    ) -> (Vec<GainCommand>, Vec<String>, bool) {
        let mut commands = Vec::new();
        let mut compensators = Vec::new();
        let mut deferred = false;
        for c in &plan.commands {
            let Some(robot) = team.robots.iter().find(|r| r.name == c.robot) else {
                continue;
            };
            // Compensating: commanded away from its own gains (a weakened one too).
            if differs(&c.kp, &robot.own_kp, self.cfg.gain_tolerance) {
                compensators.push(c.robot.clone());
            }
            let Ok(target) = Id::new(c.robot.clone()) else {
                continue;
            };
            // What it runs without a new command: the last one we sent, else the gains
            // it reports (nothing is recorded for a command not sent, so a weakened
            // partner whose plan is its own gains is sent nothing once it runs them).
            let reference = self.last_sent.get(&c.robot).copied().or_else(|| {
                self.partners
                    .get(&target)
                    .and_then(|r| r.state.as_ref())
                    .and_then(|s| s.kp.as_ref().map(Matrix6::from_wire))
            });
            if reference.is_some_and(|k| !differs(&c.kp, &k, self.cfg.gain_tolerance)) {
                continue;
            }
            // At most max_commands_per_s to one partner in any second: beyond it the
            // command waits and the plan is made again from the latest states.
            let now = self.now;
            let recent = self.sent_at.entry(c.robot.clone()).or_default();
            while recent.front().is_some_and(|t| now - t >= 1.0) {
                recent.pop_front();
            }
            if recent.len() >= self.cfg.max_commands_per_s as usize {
                tracing::warn!(target = %c.robot, limit = self.cfg.max_commands_per_s, "command rate limit: waiting");
                deferred = true;
                continue;
            }
            recent.push_back(now);
            let header = self
                .gains_hdr
                .entry(target.clone())
                .or_insert_with(|| HeaderSource::new(self.id.clone()))
                .next(self.now);
            let cmd = GainCommand {
                header,
                target: c.robot.clone(),
                command_id: self.next_command_id,
                epoch: self.epoch,
                kp: c.kp.to_wire(),
                ramp_start,
                ramp_duration,
                reason: reason.to_string(),
            };
            self.next_command_id += 1;
            tracing::info!(
                weakened = ?plan.weakened,
                target = %c.robot,
                kp_diagonal = ?diagonal(&c.kp),
                ramp_start,
                ramp_duration,
                command_id = cmd.command_id,
                "compensation command"
            );
            self.last_sent.insert(c.robot.clone(), c.kp);
            commands.push(cmd);
        }
        (commands, compensators, deferred)
    }

    /// The `compensation` (or `relaxation`) event of commands just sent.
    fn compensation_event(
        &mut self,
        plan: &dyad_team::Plan,
        commands: &[GainCommand],
        reason: &str,
        (ramp_start, ramp_duration): (f64, f64),
    ) -> Event {
        self.compensations += 1;
        self.commands_sent += commands.len() as u64;
        let kind = if plan.weakened.is_empty() {
            EventKind::Relaxation
        } else {
            EventKind::Compensation
        };
        let targets: Vec<&str> = commands.iter().map(|c| c.target.as_str()).collect();
        let mut e = self.event(
            kind,
            None,
            format!("{reason}: commanded {}", targets.join(", ")),
        );
        let command_ids: Vec<u64> = commands.iter().map(|c| c.command_id).collect();
        e.data = Some(serde_json::json!({
            "weakened": plan.weakened,
            "targets": targets,
            "epoch": self.epoch,
            "command_ids": command_ids,
            "cause": self.cause.as_ref().map(|(partner, seq)| serde_json::json!({
                "partner": partner, "seq": seq,
            })),
            "ramp_start": ramp_start,
            "ramp_duration": ramp_duration,
            "remaining_deficit_norm": plan.remaining_deficit_norm,
            // What the deficit a bound leaves moves the load by under the reference wrench
            // (m, world axes, translation): the plan's own prediction of what it costs.
            "deviation_growth_m": plan.deviation_growth.map(|g| g.fixed_rows::<3>(0).norm()),
        }));
        e
    }

    /// The status's compensation after a plan, and the `bound_binds` alarm raised or
    /// cleared.
    fn record_plan(&mut self, plan: &dyad_team::Plan, compensators: Vec<String>) -> Option<Event> {
        self.compensation = CompensationStatus {
            active: !compensators.is_empty(),
            weakened: plan.weakened.clone(),
            compensators,
            remaining_deficit_norm: plan.remaining_deficit_norm,
            bound_binds: plan.bound_binds,
            binding_bounds: plan.binding_bounds.clone(),
            deviation_growth: plan.deviation_growth.map(|g| {
                let mut v = [0.0; 6];
                v.copy_from_slice(g.as_slice());
                v
            }),
        };
        if plan.bound_binds {
            let growth = plan
                .deviation_growth
                .map(|g| g.fixed_rows::<3>(0).norm())
                .unwrap_or(0.0);
            self.raise(
                AlarmKind::BoundBinds,
                None,
                format!(
                    "a compensator's envelope binds ({}): remaining deficit {:.3}, deviation grows by {:.1} µm",
                    plan.binding_bounds.join(", "),
                    plan.remaining_deficit_norm,
                    growth * 1e6
                ),
            )
        } else {
            self.clear(AlarmKind::BoundBinds, None)
        }
    }

    /// The compensation as the last plan left it (what the team status reports).
    pub fn compensation(&self) -> &CompensationStatus {
        &self.compensation
    }

    /// The team status now (full-form K_team from the partners' reported stiffness).
    pub fn status(&mut self) -> TeamStatus {
        let mut summaries = Vec::new();
        let mut partners = Vec::new();
        let mut robot_points = Vec::new();
        let mut all_points = Vec::new();
        for (id, rec) in &self.partners {
            let Some(kind) = rec.kind() else { continue };
            summaries.push(PartnerSummary {
                id: id.to_string(),
                kind,
                alive: rec.alive,
                stale: self.is_stale(rec),
                last_stamp: rec.last_stamp,
            });
            let Some(st) = &rec.state else { continue };
            let p = Vector3::from_wire(&st.grasp_point);
            let partner = match kind {
                PartnerKind::Robot => {
                    robot_points.push(p);
                    Partner::robot(id.to_string(), p, Matrix6::from_wire(&st.stiffness))
                }
                PartnerKind::Human => {
                    let k = human_estimate(rec).map(|(k, _)| k).unwrap_or_else(|| {
                        Matrix6::from_wire(&st.stiffness)
                            .fixed_view::<3, 3>(0, 0)
                            .into()
                    });
                    Partner::human(id.to_string(), p, k)
                }
            };
            all_points.push(p);
            match partner {
                Ok(p) => partners.push(p),
                Err(e) => tracing::debug!(partner = %id, error = %e, "left out of the status"),
            }
        }
        let points = if robot_points.is_empty() {
            &all_points
        } else {
            &robot_points
        };
        let o = if points.is_empty() {
            Vector3::zeros()
        } else {
            points.iter().sum::<Vector3<f64>>() / points.len() as f64
        };
        let mut k_team = [[0.0; 6]; 6];
        let mut deviation = [0.0; 6];
        let mut polytope = None;
        let mut singular = None;
        if !partners.is_empty() {
            match Team::with_reference_point(partners, o) {
                Ok(team) => {
                    k_team = team.team_stiffness().to_wire();
                    match team.deviation(&self.reference_wrench) {
                        Ok(d) => deviation.copy_from_slice(d.as_slice()),
                        Err(e) => singular = Some(e.to_string()),
                    }
                    if let Some(b) = &self.wrench_box
                        && let Ok(p) = team.deviation_polytope(b)
                    {
                        let s = p.summary();
                        polytope = Some(PolytopeSummary {
                            vertices: s.vertices,
                            volume: s.volume,
                            extents: s.extents,
                            max_norm: s.max_norm,
                        });
                    }
                }
                Err(e) => singular = Some(e.to_string()),
            }
        }
        let _ = match singular {
            Some(msg) => self.raise(
                AlarmKind::SingularTeam,
                None,
                format!("no prediction: {msg}"),
            ),
            None => self.clear(AlarmKind::SingularTeam, None),
        };
        TeamStatus {
            header: self.status_hdr.next(self.now),
            epoch: self.epoch,
            model: match self.model {
                TeamModel::Full => PredictionModel::Full,
                TeamModel::Paper => PredictionModel::Paper,
            },
            reference_point: [o.x, o.y, o.z],
            reference_wrench: self.cfg.reference_wrench,
            partners: summaries,
            team_stiffness: k_team,
            predicted_deviation: deviation,
            polytope,
            compensation: self.compensation.clone(),
            alarms: self.alarms.clone(),
            rejected: Default::default(),
        }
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
fn tank_budget(st: &PartnerState, lambda: &Matrix6<f64>, own: &Matrix6<f64>) -> Option<TankBudget> {
    let tank = st.tank.as_ref()?;
    let e = Vector6::from_wire(st.pose_error.as_ref()?);
    let applied = st.kp.as_ref().map_or(*own, Matrix6::from_wire);
    let returned = 0.5 * e.dot(&(lambda * (applied - own) * e));
    Some(TankBudget {
        pose_error: e,
        budget: (tank.budget() + returned).max(0.0),
    })
}

fn effective_own(rec: &PartnerRecord) -> Option<OwnGains> {
    let st = rec.state.as_ref()?;
    if let Some(r) = &rec.ramp {
        return Some((
            Matrix6::from_wire(&r.target_kp),
            Some((r.start, r.duration)),
        ));
    }
    let own = st.own_kp.as_ref().or(st.kp.as_ref())?;
    Some((Matrix6::from_wire(own), None))
}

/// A human's (estimate, rested) translational stiffness.
fn human_estimate(rec: &PartnerRecord) -> Option<(Matrix3<f64>, Matrix3<f64>)> {
    let st = rec.state.as_ref()?;
    let k = st
        .stiffness_position
        .as_ref()
        .map(Matrix3::from_wire)
        .unwrap_or_else(|| {
            Matrix6::from_wire(&st.stiffness)
                .fixed_view::<3, 3>(0, 0)
                .into()
        });
    let nominal = st
        .nominal_stiffness_position
        .as_ref()
        .map(Matrix3::from_wire)
        .unwrap_or(k);
    Some((k, nominal))
}

#[cfg(test)]
mod tests {
    use super::*;
    use dyad_deviation::robot_world_stiffness;

    fn diag6(k: f64) -> Matrix6<f64> {
        Matrix6::identity() * k
    }

    /// A robot partner's state: a symmetric positive definite Λ (not a Panda's: the logic
    /// does not care), nominal K_Px 500·I, own gains `own`·I, applied `kp`·I.
    fn robot(name: &str, own: f64, kp: f64, stamp: f64, seq: u64) -> (Id, PartnerState) {
        let id = Id::new(name).unwrap();
        let (rotation, grasp) = match name {
            "left" => (Matrix3::identity(), [0.5, 0.0, 0.5]),
            _ => (
                *nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI)
                    .matrix(),
                [0.8, 0.0, 0.5],
            ),
        };
        let lambda = Matrix6::from_fn(|i, j| if i == j { 3.0 + i as f64 } else { 0.1 });
        let mut header = HeaderSource::new(id.clone()).next(stamp);
        header.seq = seq;
        let state = PartnerState {
            header,
            kind: PartnerKind::Robot,
            controller: "cartesian_computed_torque".into(),
            base_rotation: rotation.to_wire(),
            grasp_point: grasp,
            grasp_rotation: Matrix3::identity().to_wire(),
            apparent_mass: Some(lambda.to_wire()),
            kp: Some(diag6(kp).to_wire()),
            kd: None,
            own_kp: Some(diag6(own).to_wire()),
            nominal_kp: Some(diag6(500.0).to_wire()),
            stiffness: robot_world_stiffness(&lambda, &rotation, &diag6(kp)).to_wire(),
            stiffness_position: None,
            nominal_stiffness_position: None,
            external_wrench: None,
            pose_error: None,
            applied_command: None,
            envelope: None,
            planned_ramps: vec![],
            rejected: Default::default(),
            safe_hold: false,
            jacobian: None,
            torque_rate_limit: None,
            tank: None,
        };
        (id, state)
    }

    fn coordinator(policy: Policy) -> Coordinator {
        Coordinator::new(Id::new("coordinator").unwrap(), vec![], policy, 1)
    }

    /// Two robots at full strength, planning enabled, then the left one weakens to 250
    /// (unannounced): what the logic publishes for the weakening, and its status after.
    fn left_weakens(compensate: bool) -> (Coordinator, Outputs, TeamStatus) {
        let cfg = Policy {
            compensate,
            ..Policy::default()
        };
        let mut logic = coordinator(cfg);
        for (id, s) in [
            robot("left", 500.0, 500.0, 0.0, 0),
            robot("right", 500.0, 500.0, 0.0, 0),
        ] {
            logic.on_liveness(id.clone(), true);
            logic.on_state(id, s);
        }
        let out = logic.enable_planning();
        assert!(
            out.commands.is_empty(),
            "nothing to compensate at full strength"
        );
        // The trusted clock (the simulator's) runs on with the partners.
        logic.on_sim_time(0.1);
        let (id, s) = robot("left", 250.0, 250.0, 0.1, 1);
        let out = logic.on_state(id, s);
        let status = logic.status();
        (logic, out, status)
    }

    /// A person's estimate and a robot, planning enabled; then the estimate falls to 60 %
    /// stamped `stamp` and is heard when the robot's clock is at `heard`: the ramp start
    /// of the compensating command, with `lead` (s).
    fn human_ramp_start(lead: f64, stamp: f64, heard: f64) -> f64 {
        let mut logic = coordinator(Policy {
            command_lead: lead,
            ..Policy::default()
        });
        let rested = Matrix3::identity() * 400.0;
        let grasp = Vector3::new(0.6, 0.0, 0.5);
        let human = |k: f64, t: f64, seq: u64| {
            let mut header = HeaderSource::new(Id::new("human").unwrap()).next(t);
            header.seq = seq;
            crate::human_state(header, &(Matrix3::identity() * k), &rested, &grasp)
        };
        let hid = Id::new("human").unwrap();
        let (rid, r0) = robot("left", 500.0, 500.0, 0.0, 0);
        for id in [&rid, &hid] {
            logic.on_liveness(id.clone(), true);
        }
        logic.on_state(rid.clone(), r0);
        logic.on_state(hid.clone(), human(400.0, 0.0, 0));
        assert!(logic.enable_planning().commands.is_empty());
        // The robot runs ahead (lock-step: the person's process is not in the loop).
        logic.on_sim_time(heard);
        let (_, r1) = robot("left", 500.0, 500.0, heard, 1);
        logic.on_state(rid, r1);
        let out = logic.on_state(hid, human(240.0, stamp, 1));
        assert_eq!(out.commands.len(), 1, "the robot stiffens for the person");
        out.commands[0].ramp_start
    }

    /// A human estimate's compensation starts `command_lead` after the estimate's stamp,
    /// however late it was heard within the lead (what the offline runner decides, which
    /// hears it at its stamp); once the lead has passed, `command_lead` after now.
    #[test]
    fn a_human_estimate_ramps_from_its_stamp_not_from_when_it_was_heard() {
        let on_time = human_ramp_start(0.2, 1.0, 1.0);
        let late = human_ramp_start(0.2, 1.0, 1.05);
        assert!((on_time - 1.2).abs() < 1e-12, "{on_time}");
        assert_eq!(late, on_time, "heard 50 ms later, within the 0.2 s lead");
        let past = human_ramp_start(0.01, 1.0, 1.05);
        assert!((past - 1.06).abs() < 1e-12, "lead passed: from now, {past}");
    }

    /// Two robots, planning enabled, `lead` (s); the simulator's status says `heard`
    /// before the left arm's unannounced weakening stamped 1 s arrives: the ramp start of
    /// the compensating command.
    fn unannounced_ramp_start(lead: f64, heard: f64) -> f64 {
        let mut logic = coordinator(Policy {
            command_lead: lead,
            ..Policy::default()
        });
        for (id, s) in [
            robot("left", 500.0, 500.0, 0.0, 0),
            robot("right", 500.0, 500.0, 0.0, 0),
        ] {
            logic.on_liveness(id.clone(), true);
            logic.on_state(id, s);
        }
        assert!(logic.enable_planning().commands.is_empty());
        logic.on_sim_time(heard);
        let (id, s) = robot("left", 250.0, 250.0, 1.0, 1);
        let out = logic.on_state(id, s);
        assert_eq!(out.commands.len(), 1, "the right arm stiffens");
        out.commands[0].ramp_start
    }

    /// An unannounced weakening is answered `command_lead` after the causing state's
    /// stamp, however far the simulator's clock ran ahead within the lead (the offline
    /// runner hears it at its stamp); once the lead has passed, `command_lead` after now.
    #[test]
    fn an_unannounced_change_ramps_from_its_stamp_not_from_the_simulators_clock() {
        let on_time = unannounced_ramp_start(0.003, 1.0);
        assert!((on_time - 1.003).abs() < 1e-12, "{on_time}");
        let ahead = unannounced_ramp_start(0.003, 1.002);
        assert_eq!(ahead, on_time, "the clock 2 ms ahead, within the 3 ms lead");
        let past = unannounced_ramp_start(0.003, 1.01);
        assert!(
            (past - 1.013).abs() < 1e-12,
            "lead passed: from now, {past}"
        );
    }

    /// Two robots, planning enabled, a 3 ms lead; the simulator's status says `heard`
    /// before both arms' states stamped 1 s arrive (the right's first), the left's announcing the ramp to 250
    /// 1/s² it began at 0.9 s (0.5 s long): the compensating commands' ramp (start, end).
    fn joined_ramp(heard: f64) -> (f64, f64) {
        let mut logic = coordinator(Policy {
            command_lead: 0.003,
            ..Policy::default()
        });
        for (id, s) in [
            robot("left", 500.0, 500.0, 0.0, 0),
            robot("right", 500.0, 500.0, 0.0, 0),
        ] {
            logic.on_liveness(id.clone(), true);
            logic.on_state(id, s);
        }
        assert!(logic.enable_planning().commands.is_empty());
        logic.on_sim_time(heard);
        let (right, s) = robot("right", 500.0, 500.0, 1.0, 1);
        assert!(logic.on_state(right, s).commands.is_empty());
        let (left, mut s) = robot("left", 400.0, 400.0, 1.0, 1);
        s.planned_ramps = vec![dyad_proto::messages::PlannedRamp {
            start: 0.9,
            duration: 0.5,
            target_kp: diag6(250.0).to_wire(),
            reason: "test".into(),
        }];
        let out = logic.on_state(left, s);
        assert!(!out.commands.is_empty(), "the team is compensated");
        // Every command joins the ramp alike.
        let ramps: Vec<(f64, f64)> = out
            .commands
            .iter()
            .map(|c| (c.ramp_start, c.ramp_start + c.ramp_duration))
            .collect();
        assert!(ramps.iter().all(|r| *r == ramps[0]), "{ramps:?}");
        ramps[0]
    }

    /// A ramp under way is joined `command_lead` after the announcing state's stamp,
    /// however far the simulator's clock ran ahead within the lead, and ends with it.
    #[test]
    fn an_announced_ramp_under_way_is_joined_from_its_stamp() {
        let (start, end) = joined_ramp(1.0);
        assert!((start - 1.003).abs() < 1e-12, "{start}");
        assert!((end - 1.4).abs() < 1e-12, "{end}");
        assert_eq!(joined_ramp(1.002), (start, end), "the clock 2 ms ahead");
        let (late, end) = joined_ramp(1.01);
        assert!(
            (late - 1.013).abs() < 1e-12,
            "lead passed: from now, {late}"
        );
        assert!((end - 1.4).abs() < 1e-12, "{end}");
    }

    /// A restarted coordinator (epoch 2) that has heard only the compensated right arm
    /// (running epoch 1's command) waits for the expected left arm instead of planning for
    /// the right alone — which relaxes it to nominal — and then keeps its gains.
    #[test]
    fn a_restart_waits_for_the_expected_partners_before_it_plans() {
        let expected = vec![Id::new("left").unwrap(), Id::new("right").unwrap()];
        let mut logic = Coordinator::new(
            Id::new("coordinator").unwrap(),
            expected,
            Policy::default(),
            2,
        );
        let mut gate = StartGate::new(0.5, 10.0);
        let (id, mut right) = robot("right", 500.0, 500.0, 3.0, 0);
        // What the first coordinator's plan gave it (epoch 1), in the same team.
        let (_, first, _) = left_weakens(true);
        let kp = first.commands[0].kp;
        right.kp = Some(kp);
        right.applied_command = Some(dyad_proto::messages::CommandRef {
            epoch: 1,
            command_id: 1,
        });
        logic.on_liveness(id.clone(), true);
        logic.on_state(id, right);
        assert_eq!(logic.inherited_compensation(), vec!["right".to_string()]);
        assert!(
            gate.poll(0.6, &mut logic).is_none(),
            "left not heard: no plan yet"
        );
        assert!(!gate.planning());
        let (id, left) = robot("left", 250.0, 250.0, 3.0, 0);
        logic.on_liveness(id.clone(), true);
        logic.on_state(id, left);
        let out = gate
            .poll(0.7, &mut logic)
            .expect("every expected partner heard: planning");
        assert!(
            out.commands
                .iter()
                .all(|c| c.target != "right" || c.kp == kp),
            "the right arm keeps its compensation: {:?}",
            out.commands
        );
    }

    /// Without expected partners the gate plans at the end of the grace from what it has
    /// heard: for the right arm alone, nobody is weak, and it is relaxed (the jolt the
    /// expected list prevents; the coordinator warns of it).
    #[test]
    fn without_expected_partners_a_restart_plans_for_the_partners_heard() {
        let mut logic = Coordinator::new(
            Id::new("coordinator").unwrap(),
            vec![],
            Policy::default(),
            2,
        );
        let mut gate = StartGate::new(0.5, 10.0);
        let (id, mut right) = robot("right", 500.0, 500.0, 3.0, 0);
        right.kp = Some(diag6(900.0).to_wire());
        right.applied_command = Some(dyad_proto::messages::CommandRef {
            epoch: 1,
            command_id: 1,
        });
        logic.on_liveness(id.clone(), true);
        logic.on_state(id, right);
        let out = gate.poll(0.6, &mut logic).expect("grace over: planning");
        assert_eq!(out.commands.len(), 1, "{:?}", out.commands);
        assert_eq!(
            out.commands[0].kp,
            diag6(500.0).to_wire(),
            "relaxed to nominal"
        );
    }

    #[test]
    fn a_compensating_coordinator_commands_the_partner() {
        let (logic, out, status) = left_weakens(true);
        assert_eq!(out.commands.len(), 1);
        assert_eq!(out.commands[0].target, "right");
        assert!(out.commands[0].kp[2][2] > 500.0, "the right arm stiffens");
        assert_eq!(logic.commands_sent, 1);
        assert!(status.compensation.active);
        assert_eq!(status.compensation.compensators, vec!["right".to_string()]);
        assert!(status.compensation.remaining_deficit_norm < 1e-6);
    }

    #[test]
    fn a_monitor_only_coordinator_reports_the_weakening_and_commands_nothing() {
        let (mut logic, out, status) = left_weakens(false);
        assert!(out.commands.is_empty(), "{:?}", out.commands);
        assert_eq!(logic.commands_sent, 0);
        assert_eq!(logic.compensations, 0);
        assert!(
            out.events
                .iter()
                .any(|e| e.kind == EventKind::Weakening && e.partner.as_deref() == Some("left")),
            "{:?}",
            out.events
        );
        assert!(out.events.iter().all(|e| e.kind != EventKind::Compensation));
        let c = &status.compensation;
        assert_eq!(c.weakened, vec!["left".to_string()]);
        assert!(!c.active);
        assert!(c.compensators.is_empty());
        // The deficit stays open, and the load sags further under the reference wrench.
        assert!(
            c.remaining_deficit_norm > 100.0,
            "{}",
            c.remaining_deficit_norm
        );
        let growth = c.deviation_growth.expect("deviation growth");
        assert!(growth[2] < 0.0, "{growth:?}");
        assert!(status.predicted_deviation[2] < 0.0);
        assert!(status.alarms.is_empty(), "{:?}", status.alarms);
        // The left arm recovers: a recovery, still no command, nothing left open.
        logic.on_sim_time(0.2);
        let (id, s) = robot("left", 500.0, 500.0, 0.2, 2);
        let out = logic.on_state(id, s);
        assert!(out.commands.is_empty());
        assert!(out.events.iter().any(|e| e.kind == EventKind::Recovery));
        let c = logic.status().compensation;
        assert!(c.weakened.is_empty());
        assert_eq!(c.remaining_deficit_norm, 0.0);
    }

    /// The right arm is in its safe hold when the left one weakens: the plan does not
    /// command it, and the left arm (a weakened partner may compensate within its
    /// envelope) takes the compensation alone.
    #[test]
    fn a_partner_in_its_safe_hold_is_not_commanded() {
        let mut logic = coordinator(Policy::default());
        let (left, l) = robot("left", 500.0, 500.0, 0.0, 0);
        let (right, mut r) = robot("right", 500.0, 500.0, 0.0, 0);
        r.safe_hold = true;
        for (id, s) in [(left, l), (right, r.clone())] {
            logic.on_liveness(id.clone(), true);
            logic.on_state(id, s);
        }
        assert!(logic.enable_planning().commands.is_empty());
        logic.on_sim_time(0.1);
        let (right, mut r1) = robot("right", 500.0, 500.0, 0.1, 1);
        r1.safe_hold = true;
        logic.on_state(right, r1);
        let (id, s) = robot("left", 250.0, 250.0, 0.1, 1);
        let out = logic.on_state(id, s);
        assert!(
            out.commands.iter().all(|c| c.target != "right"),
            "{:?}",
            out.commands
        );
        assert_eq!(
            logic.status().compensation.compensators,
            vec!["left".to_string()]
        );
    }

    /// The left arm falls silent (its states stop; the right's go on). Held in the plan
    /// by default: nothing is commanded. With `lost_robot = compensate` the right arm
    /// stiffens for it, the left is never commanded, the status names it weakened; once
    /// the left is heard again the right returns to its own gains.
    #[test]
    fn a_silent_robot_is_held_or_compensated_for_as_the_policy_says() {
        let silence = |lost_robot: LostRobot| {
            let mut logic = planning_pair(Policy {
                lost_robot,
                ..Policy::default()
            });
            // Past stale_after (0.1 s) the left's last state, at 0, is old.
            let commands = right_alone(&mut logic, 1..=3);
            (logic, commands)
        };
        let (_, held) = silence(LostRobot::Hold);
        assert!(held.is_empty(), "held in the plan: {held:?}");

        let (mut logic, sent) = silence(LostRobot::Compensate);
        assert!(!sent.is_empty(), "the right arm compensates");
        assert!(sent.iter().all(|c| c.target == "right"), "{sent:?}");
        let stiffer = Matrix6::from_wire(&sent[sent.len() - 1].kp);
        assert!(stiffer.trace() > 6.0 * 500.0 * 1.5, "{stiffer}");
        let status = logic.status();
        assert_eq!(status.compensation.weakened, vec!["left".to_string()]);
        assert_eq!(status.compensation.compensators, vec!["right".to_string()]);

        // The left is heard again, at full strength: the right relaxes to its own gains.
        logic.on_sim_time(0.2);
        let (left, l) = robot("left", 500.0, 500.0, 0.2, 1);
        let mut back = logic.on_state(left, l).commands;
        back.extend(logic.tick().commands);
        let relaxed = back
            .iter()
            .rev()
            .find(|c| c.target == "right")
            .map(|c| Matrix6::from_wire(&c.kp))
            .expect("a command back to the right's own gains");
        assert!((relaxed - diag6(500.0)).norm() < 1e-6 * 500.0, "{relaxed}");
        assert!(logic.status().compensation.weakened.is_empty());
    }

    /// tests/hosts.rs run B's case: the left arm weakened and compensated, then silent
    /// (compensated for whole), then heard again, still weakened: the right arm returns
    /// to the compensation of the weakening, not to its gains for a silent partner.
    #[test]
    fn a_weakened_robot_heard_again_gets_its_compensation_back() {
        let mut logic = planning_pair(Policy {
            lost_robot: LostRobot::Compensate,
            ..Policy::default()
        });
        let last_right = |commands: &[GainCommand]| {
            commands
                .iter()
                .rev()
                .find(|c| c.target == "right")
                .map(|c| Matrix6::from_wire(&c.kp))
        };
        // The left weakens to 250 (unannounced) at 0.05.
        logic.on_sim_time(0.05);
        let (right, r) = robot("right", 500.0, 500.0, 0.05, 1);
        logic.on_state(right, r);
        let (left, l) = robot("left", 250.0, 250.0, 0.05, 1);
        let mut out = logic.on_state(left, l).commands;
        out.extend(logic.tick().commands);
        let for_weakening = last_right(&out).expect("the right compensates the weakening");
        // The left's team link is cut: its token vanishes, its states stop; the right's go
        // on.
        let mut silent = logic.on_liveness(Id::new("left").unwrap(), false).commands;
        silent.extend(right_alone(&mut logic, 2..=6));
        let for_silence = last_right(&silent).expect("the right compensates the silence");
        assert!(
            for_silence.trace() > for_weakening.trace() * 1.05,
            "{for_silence} vs {for_weakening}"
        );
        // The link is back: the left is heard again, still at 250, its state before its
        // token.
        let mut back = Vec::new();
        for k in 7..=9u64 {
            let t = 0.05 * k as f64;
            logic.on_sim_time(t);
            let (left, l) = robot("left", 250.0, 250.0, t, k);
            back.extend(logic.on_state(left.clone(), l).commands);
            if k == 7 {
                back.extend(logic.on_liveness(left, true).commands);
            }
            let (right, r) = robot("right", 500.0, 500.0, t, k);
            back.extend(logic.on_state(right, r).commands);
            back.extend(logic.tick().commands);
        }
        let returned = last_right(&back).expect("a command back to the weakening's compensation");
        assert!(
            (returned - for_weakening).norm() < 1e-6 * for_weakening.norm(),
            "{returned} vs {for_weakening}"
        );
    }

    /// Only the right arm is heard, at full strength, at t = 0.05 k s for each k of
    /// `ticks` (the clock and a status tick with each): the commands that go out.
    fn right_alone(
        logic: &mut Coordinator,
        ticks: std::ops::RangeInclusive<u64>,
    ) -> Vec<GainCommand> {
        let mut commands = Vec::new();
        for k in ticks {
            let t = 0.05 * k as f64;
            logic.on_sim_time(t);
            let (right, r) = robot("right", 500.0, 500.0, t, k);
            commands.extend(logic.on_state(right, r).commands);
            commands.extend(logic.tick().commands);
        }
        commands
    }

    /// A team of two robots at full strength, planning, with the trusted clock at 0.
    fn planning_pair(cfg: Policy) -> Coordinator {
        let mut logic = coordinator(cfg);
        logic.on_sim_time(0.0);
        for (id, s) in [
            robot("left", 500.0, 500.0, 0.0, 0),
            robot("right", 500.0, 500.0, 0.0, 0),
        ] {
            logic.on_liveness(id.clone(), true);
            logic.on_state(id, s);
        }
        assert!(logic.enable_planning().commands.is_empty());
        logic
    }

    #[test]
    fn one_sender_cannot_push_the_clock_away_from_the_team() {
        let mut logic = planning_pair(Policy::default());
        // Far ahead of everybody else: refused outright.
        let left = Id::new("left").unwrap();
        let e = logic.admit_state(&left, 1e11).unwrap_err();
        assert_eq!(e.reason, dyad_proto::RejectReason::FromFuture);
        // Just inside the tolerance, again and again: the clock stays within half a
        // stale_after of the others, so the right arm's genuine states stay fresh.
        for k in 0..100 {
            let stamp = 0.01 * k as f64;
            logic.on_sim_time(stamp);
            let (id, s) = robot("right", 500.0, 500.0, stamp, k);
            logic.admit_state(&id, stamp).unwrap();
            logic.on_state(id, s);
            let forged = stamp + 0.99;
            logic.admit_state(&left, forged).unwrap();
            let (id, s) = robot("left", 500.0, 500.0, forged, 1000 + k);
            logic.on_state(id, s);
            assert!(
                logic.now() <= stamp + 0.05 + 1e-12,
                "{} at {stamp}",
                logic.now()
            );
            let right = Id::new("right").unwrap();
            assert!(logic.admit_state(&right, stamp).is_ok());
        }
        let out = logic.tick();
        assert!(
            !out.events
                .iter()
                .any(|e| e.kind == EventKind::Alarm && e.partner.as_deref() == Some("right")),
            "{:?}",
            out.events
        );
    }

    #[test]
    fn a_team_whose_clock_jumps_together_is_admitted_again() {
        // No trusted clock: the partners' stamps are the only clock (the coordinator
        // stalled for 5 s of their time, say).
        let mut logic = coordinator(Policy::default());
        let admit = |logic: &mut Coordinator, name: &str, stamp: f64, seq: u64| {
            let (id, s) = robot(name, 500.0, 500.0, stamp, seq);
            let r = logic.admit_state(&id, stamp);
            if r.is_ok() {
                logic.on_state(id, s);
            }
            r.map_err(|e| e.reason)
        };
        assert_eq!(admit(&mut logic, "left", 1.0, 0), Ok(()));
        assert_eq!(admit(&mut logic, "right", 1.0, 0), Ok(()));
        // The first jumped state is ahead of everybody else's: refused, but claimed.
        assert_eq!(
            admit(&mut logic, "left", 6.0, 1),
            Err(dyad_proto::RejectReason::FromFuture)
        );
        // The other partner agrees with that claim: admitted, and then the first too.
        assert_eq!(admit(&mut logic, "right", 6.0, 1), Ok(()));
        assert_eq!(admit(&mut logic, "left", 6.01, 2), Ok(()));
        assert!((logic.now() - 6.01).abs() < 1e-12, "{}", logic.now());
        // One sender alone still cannot vouch for itself, however often it claims.
        for k in 0..10 {
            assert_eq!(
                admit(&mut logic, "left", 100.0 + k as f64, 3 + k),
                Err(dyad_proto::RejectReason::FromFuture)
            );
        }
        assert_eq!(admit(&mut logic, "right", 6.02, 2), Ok(()));
    }

    #[test]
    fn an_oscillating_partner_is_held_not_followed() {
        let mut logic = planning_pair(Policy::default());
        let mut commands = 0;
        let mut flapping = 0;
        // Forged and genuine states alternating: 250, 500, 250, 500, … every 10 ms.
        for k in 1..=100_u64 {
            let t = 0.01 * k as f64;
            logic.on_sim_time(t);
            let kp = if k % 2 == 1 { 250.0 } else { 500.0 };
            let (id, s) = robot("left", kp, kp, t, k);
            let mut out = logic.on_state(id, s);
            let (rid, mut rs) = robot("right", 500.0, 500.0, t, k);
            rs.kp = logic.last_sent.get("right").map(ToWire::to_wire).or(rs.kp);
            out.merge(logic.on_state(rid, rs));
            out.merge(logic.tick());
            commands += out.commands.len();
            for e in &out.events {
                if e.kind == EventKind::Flapping
                    || (e.kind == EventKind::Alarm
                        && e.data.as_ref().is_some_and(|d| d["alarm"] == "flapping"))
                {
                    flapping += 1;
                }
            }
        }
        // Six reversals make it flapping: a handful of commands, then none.
        assert_eq!(flapping, 1, "one flapping report");
        assert!(
            commands <= 8,
            "{commands} commands for 100 alternating states"
        );
        let status = logic.status();
        assert!(
            status.alarms.iter().any(|a| a.kind == AlarmKind::Flapping),
            "{:?}",
            status.alarms
        );
        // Steady again (a genuine weakening that stays): followed once the window passed.
        let mut sent = 0;
        for k in 101..=300_u64 {
            let t = 0.01 * k as f64;
            logic.on_sim_time(t);
            let (id, s) = robot("left", 250.0, 250.0, t, k);
            sent += logic.on_state(id, s).commands.len();
            sent += logic.tick().commands.len();
        }
        assert!(sent >= 1, "the steady weakening is compensated");
        assert!(
            !logic
                .status()
                .alarms
                .iter()
                .any(|a| a.kind == AlarmKind::Flapping),
            "the flapping alarm cleared"
        );
    }

    #[test]
    fn commands_to_one_partner_are_capped_per_second() {
        let mut logic = planning_pair(Policy {
            max_commands_per_s: 5,
            flap_reversals: 1000,
            ..Policy::default()
        });
        let mut times = Vec::new();
        // A partner whose gains fall a little every 10 ms for 2 s: 200 re-plans due.
        for k in 1..=200_u64 {
            let t = 0.01 * k as f64;
            logic.on_sim_time(t);
            let kp = 500.0 - k as f64;
            let (id, s) = robot("left", kp, kp, t, k);
            let mut out = logic.on_state(id, s);
            out.merge(logic.tick());
            times.extend(out.commands.iter().map(|c| c.header.stamp));
        }
        for w in times.windows(6) {
            assert!(w[5] - w[0] >= 1.0 - 1e-9, "6 commands within 1 s: {w:?}");
        }
        assert!(times.len() >= 10, "{} commands", times.len());
    }
}
