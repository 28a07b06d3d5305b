//! The simulator's stepping thread: the plant and its arms served over libfranka's
//! protocol (`dyad_fci`), one [`ArmServer`] per arm, as a Franka control box serves its
//! arm. No Zenoh here: what observers need goes to the team side through wait-free
//! buffers ([`crate::team`]), which publishes it with drop semantics, so that no reader of
//! the bus can hold a tick up.
//!
//! A run has three parts:
//!
//! 1. **Waiting for the arms**: the world frozen at its start, every arm's state streamed
//!    at 1 kHz (message ids from 1). A client's torque control (`Move`) is acknowledged but
//!    held ([`ArmServer::hold_starts`]): its libfranka `startMotion` keeps reading idle
//!    states. Once every arm's client waits so, all are released on one message,
//!    [`WORLD_MESSAGE`] (the motions' first state, which libfranka consumes unanswered).
//! 2. **The world**: tick k is message [`WORLD_MESSAGE`] + 1 + k, at sim time k·period —
//!    the same for every arm, so every agent's robot clock is the world's. Lock-step:
//!    tick k + 1 is stepped once every arm's command for tick k arrived (or its
//!    `tick_timeout` passed); real time: tick k at wall time k·period, an arm whose command
//!    is late has its last torque repeated (the FCI's rule), counted. The robot adds
//!    gravity: the plant steps with τ_J_d + g(q). An arm whose motion ended (its client
//!    left, a reflex) is held by its brakes.
//! 3. **Lingering**: the world frozen at its end, states streamed while the team side says
//!    `finished`, until the clients have ended their motions.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use dyad_control::{ArmTorques, TorqueWatch};
use dyad_fci::{Actuation, ArmServer, ArmState, SessionState, TickCommand};
use dyad_plant::{Plant, StiffnessSchedule};
use dyad_proto::{Id, SimRunState, ToWire};
use dyad_scenario::fatigue::Fatigue;
use nalgebra::{DVector, Matrix3, Vector3};
use tracing::{info, warn};

use crate::{OnTickTimeout, RepeatedTorques, SimError, trace};

/// The message id of the world's release: tick k of the world is message
/// `WORLD_MESSAGE + 1 + k`; the states streamed while waiting for the arms count up from 1
/// below it (2³² ms ≈ 50 days of waiting). An agent whose clock is the simulator's
/// (`[robot] clock = "sim"`) reads tick = message − WORLD_MESSAGE − 1.
pub const WORLD_MESSAGE: u64 = dyad_fci::WORLD_MESSAGE;

/// The brakes of an arm whose motion ended (a stand-in for a Franka's): every joint held
/// where it stopped as a critically damped spring of this natural frequency (rad/s) in the
/// arm's own inertia, τ = g + M (ω² (q_b − q) − 2ω q̇) — in M, so that a light wrist joint
/// is as stable under the plant's step as a heavy shoulder.
const BRAKE_OMEGA: f64 = 20.0;

/// Telemetry every this many ticks (10 ms at 1 kHz: 100 Hz of sim time).
pub const TELEMETRY_EVERY: u64 = 10;

/// The longest a lock-step world waiting for its team sleeps before it looks again
/// (wall): a newer clock wakes it at once.
const FOLLOW_POLL: Duration = Duration::from_millis(1);

/// How long a lock-step world waits for a coordinator whose clock stopped (wall) before
/// it gives the clock up until it moves: under the watchdog's 0.5 s, so a stopped
/// coordinator is told as itself, not as a stall.
const TEAM_PATIENCE: Duration = Duration::from_millis(200);

/// How long a lock-step world steps in real time at its start, waiting for a first
/// coordinator's clock (wall), before it steps without a team. Racing ahead of a team
/// still starting, a world at 8–15× was 0.44 s of sim time on before the coordinator
/// heard its first states; a partner lagging since, refused as `stale`, had its
/// announcement of the reference step missed, and the compensation went out 0.74 s late
/// (the load sagged 1.92 mm, one `dyad demo --lockstep` in ten, 2026-12-24).
const TEAM_START_PATIENCE: Duration = Duration::from_secs(3);

/// One arm of the world.
pub(crate) struct ArmRun {
    pub id: Id,
    pub server: ArmServer,
    /// The torque the plant steps with (N·m, gravity included), held between ticks.
    pub tau: DVector<f64>,
    /// τ of the tick before, for `dtau_J`.
    tau_before: DVector<f64>,
    /// Where its brakes hold it, while no motion runs.
    brake: Option<DVector<f64>>,
    pub repeated: RepeatedTorques,
    pub run: u64,
    pub torques: TorqueWatch,
    /// Whether its motion ran in the world (its first torque arrived).
    controlled: bool,
}

/// A person's hand: its fatigue, and what the human service is told.
pub(crate) struct HumanRun {
    pub index: usize,
    pub plant_index: usize,
    pub grasp: Vector3<f64>,
    pub stiffness: Matrix3<f64>,
    pub fatigue: Fatigue,
    pub fraction: f64,
    pub next_update: f64,
}

/// One arm's telemetry sample.
#[derive(Clone, Debug, Default)]
pub(crate) struct ArmSample {
    pub arm: usize,
    pub tick: u64,
    pub sim_time: f64,
    pub q: Vec<f64>,
    pub v: Vec<f64>,
    pub tau_ext: Vec<f64>,
    pub repeated_in_a_row: u64,
}

/// One hand's force sample.
#[derive(Clone, Copy, Debug)]
pub(crate) struct HandSample {
    pub human: usize,
    pub sim_time: f64,
    pub force: [f64; 3],
    pub grasp_point: [f64; 3],
    pub stiffness_truth: Matrix3<f64>,
}

/// What the status says.
#[derive(Clone, Debug)]
pub(crate) struct StatusSample {
    pub state: SimRunState,
    pub tick: u64,
    pub sim_time: f64,
    pub deviation: [f64; 6],
    pub real_time_factor: f64,
}

/// The stepping thread's ends of the buffers to the team side: full, a sample is dropped
/// and counted, never waited for.
pub(crate) struct Outbound {
    pub status: triple_buffer::Input<StatusSample>,
    pub telemetry: rtrb::Producer<ArmSample>,
    pub hands: rtrb::Producer<HandSample>,
    pub dropped: Arc<AtomicU64>,
    /// Sim time (f64 bits) for the watchdog's events, and its beat.
    pub clock: Arc<AtomicU64>,
    pub beat: Box<dyn Fn() + Send>,
    /// How far the team's coordinator has decided, as the team side hears it.
    pub team_heard: Arc<TeamHeard>,
}

/// The newest `TeamClock`'s `heard` (f64 bits; NaN until one is heard), and the stepping
/// thread to wake when it moves.
#[derive(Debug)]
pub struct TeamHeard {
    heard: AtomicU64,
    stepping: std::sync::OnceLock<std::thread::Thread>,
}

impl Default for TeamHeard {
    fn default() -> Self {
        TeamHeard {
            heard: AtomicU64::new(f64::NAN.to_bits()),
            stepping: std::sync::OnceLock::new(),
        }
    }
}

impl TeamHeard {
    /// The team side: a clock heard; kept if it is the newest, and the stepping thread
    /// woken (no lock, no wait).
    pub fn heard(&self, t: f64) {
        let old = f64::from_bits(self.heard.load(Ordering::Acquire));
        if old.is_nan() || t > old {
            self.heard.store(t.to_bits(), Ordering::Release);
            if let Some(thread) = self.stepping.get() {
                thread.unpark();
            }
        }
    }

    fn bits(&self) -> u64 {
        self.heard.load(Ordering::Acquire)
    }
}

/// What following the team cost: the waits, and the times it was given up on.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct FollowTally {
    pub waited: Duration,
    pub ticks_waited: u64,
    pub given_up: u64,
    /// The last `heard` seen, and when it changed.
    last: Option<(u64, Instant)>,
    gave_up_on: Option<u64>,
    /// While given up: when the last tick was let go (real-time pacing).
    paced: Option<Instant>,
    /// Since when a world with no clock yet has waited for one, stepping in real time
    /// for up to [`TEAM_START_PATIENCE`].
    no_clock_since: Option<Instant>,
}

impl Outbound {
    fn push<T>(queue: &mut rtrb::Producer<T>, dropped: &AtomicU64, value: T) {
        if queue.push(value).is_err() {
            dropped.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// The world: the plant, its arms and hands, and how far it is.
pub(crate) struct Stepper {
    pub plant: Plant,
    pub arms: Vec<ArmRun>,
    pub humans: Vec<HumanRun>,
    pub human_period: f64,
    pub period: f64,
    pub substeps: usize,
    /// World ticks stepped.
    pub tick: u64,
    pub trace: Option<trace::TraceWriter>,
    pub out: Outbound,
    /// The next message id of the waiting phase (from 1).
    pub waiting_message: u64,
    pub follow: FollowTally,
}

/// How the stepping thread runs.
pub(crate) struct Pacing {
    pub lockstep: bool,
    /// Lock-step: at most this many times real time.
    pub max_real_time_factor: Option<f64>,
    pub wait_for_arms: Duration,
    pub tick_timeout: Duration,
    pub on_tick_timeout: OnTickTimeout,
    pub linger: Duration,
    /// Lock-step: step at most this far (s of sim time) past how far the team's
    /// coordinator has decided; `None`: do not wait for it.
    pub follow_team: Option<f64>,
}

/// Sleeps to start + k·period (std's sleep is a high-resolution timer on Linux; tokio's
/// has 1 ms resolution, which fires anywhere in 1–2 ms).
struct Pacer {
    start: Instant,
    period: Duration,
    k: u32,
}

impl Pacer {
    fn new(period: Duration) -> Pacer {
        Pacer {
            start: Instant::now(),
            period,
            k: 0,
        }
    }

    /// Waits for the next instant; one the thread is late for is taken at once.
    fn wait(&mut self) {
        self.k = self.k.saturating_add(1);
        let at = self.start + self.period.saturating_mul(self.k);
        let now = Instant::now();
        if at > now {
            std::thread::sleep(at - now);
        }
    }
}

impl ArmRun {
    pub fn new(
        id: Id,
        server: ArmServer,
        gravity: &DVector<f64>,
        limits: &[dyad_model::JointLimits],
    ) -> ArmRun {
        ArmRun {
            id,
            server,
            tau: gravity.clone(),
            tau_before: gravity.clone(),
            brake: None,
            repeated: RepeatedTorques::default(),
            run: 0,
            torques: TorqueWatch::new(limits),
            controlled: false,
        }
    }
}

/// `v` as the protocol's 7 joints (the FCI serves 7-joint arms; checked at the start).
fn seven(v: &DVector<f64>) -> [f64; 7] {
    let mut out = [0.0; 7];
    for (o, x) in out.iter_mut().zip(v.iter()) {
        *o = *x;
    }
    out
}

impl Stepper {
    pub fn time(&self) -> f64 {
        self.plant.time()
    }

    /// Arm `i`'s state as its robot reports it: joints, the torque it is stepped with,
    /// the flange pose in its base frame, the environment's wrench on it.
    fn arm_state(&self, i: usize) -> Result<ArmState, SimError> {
        let t = self.time();
        let arm = self
            .plant
            .arm(i)
            .map_err(|source| SimError::Plant { time: t, source })?;
        let run = &self.arms[i];
        let pose = &arm.terms().pose;
        let mut o_t_f = [0.0; 16];
        for c in 0..3 {
            for r in 0..3 {
                o_t_f[4 * c + r] = pose.rotation[(r, c)];
            }
            o_t_f[12 + c] = pose.translation[c];
        }
        o_t_f[15] = 1.0;
        // The wrench the environment applies at the flange (world → base axes).
        let rb = arm.base().rotation.transpose();
        let w = arm.constraint_wrench() + arm.applied_wrench();
        let f = rb * w.fixed_rows::<3>(0);
        let m = rb * w.fixed_rows::<3>(3);
        let dtau = (&run.tau - &run.tau_before) / self.period;
        Ok(ArmState {
            q: seven(arm.q()),
            dq: seven(arm.qdot()),
            tau_J: seven(&run.tau),
            dtau_J: seven(&dtau),
            tau_ext: seven(arm.external_joint_torque()),
            O_T_F: o_t_f,
            O_F_ext: [f.x, f.y, f.z, m.x, m.y, m.z],
        })
    }

    /// Sends every arm the state of message `message`.
    fn send_states(&mut self, message: u64) -> Result<(), SimError> {
        for i in 0..self.arms.len() {
            let state = self.arm_state(i)?;
            self.arms[i]
                .server
                .send_state(message, &state)
                .map_err(|e| SimError::Fci(format!("{}: {e}", self.arms[i].id)))?;
        }
        Ok(())
    }

    fn beat(&self) {
        self.out
            .clock
            .store(self.time().to_bits(), Ordering::Relaxed);
        (self.out.beat)();
    }

    fn status(&mut self, state: SimRunState, rtf: f64) {
        let d = self.plant.deviation();
        let s = self.out.status.input_buffer_mut();
        s.state = state;
        s.tick = self.tick;
        s.sim_time = self.plant.time();
        s.deviation = d.to_wire();
        s.real_time_factor = if rtf.is_finite() { rtf.max(0.0) } else { 0.0 };
        self.out.status.publish();
    }

    /// Part 1: the frozen world streamed at 1 kHz with every motion start held until each
    /// arm's client waits to start; then all released on [`WORLD_MESSAGE`]. `Ok(false)`:
    /// stopped meanwhile.
    pub fn wait_for_arms(&mut self, pacing: &Pacing, stop: &AtomicBool) -> Result<bool, SimError> {
        for a in &self.arms {
            a.server.hold_starts(true);
        }
        let started = Instant::now();
        let mut pacer = Pacer::new(Duration::from_millis(1));
        let mut told = Instant::now();
        loop {
            self.beat();
            self.status(SimRunState::Starting, 0.0);
            if stop.load(Ordering::Acquire) {
                info!("stop requested while waiting for the arms");
                return Ok(false);
            }
            let message = self.waiting_message;
            self.waiting_message += 1;
            self.send_states(message)?;
            let waiting: Vec<bool> = self
                .arms
                .iter()
                .map(|a| a.server.session() == SessionState::Starting)
                .collect();
            if waiting.iter().all(|w| *w) {
                break;
            }
            if started.elapsed() >= pacing.wait_for_arms {
                return Err(SimError::ArmsMissing {
                    missing: self.missing(&waiting),
                    waited: pacing.wait_for_arms,
                });
            }
            if told.elapsed() >= Duration::from_secs(5) {
                told = Instant::now();
                info!(missing = ?self.missing(&waiting), "waiting for the arms' torque control");
            }
            pacer.wait();
        }
        for a in &self.arms {
            a.server.hold_starts(false);
        }
        self.send_states(WORLD_MESSAGE)?;
        info!("every arm's torque control waits: the world starts");
        Ok(true)
    }

    fn missing(&self, waiting: &[bool]) -> Vec<String> {
        self.arms
            .iter()
            .zip(waiting)
            .filter(|(_, w)| !**w)
            .map(|(a, _)| a.id.to_string())
            .collect()
    }

    /// Part 2: steps the world to `steps` ticks (or until `stop`); its wall time.
    pub fn run_world(
        &mut self,
        steps: u64,
        pacing: &Pacing,
        stop: &AtomicBool,
        status_period: Duration,
    ) -> Result<Duration, SimError> {
        self.record_trace()?;
        let start = Instant::now();
        // Real time: one tick per period; lock-step: at most `max_real_time_factor` ×.
        let paced = match (pacing.lockstep, pacing.max_real_time_factor) {
            (false, _) => Some(self.period),
            (true, Some(f)) => Some(self.period / f),
            (true, None) => None,
        };
        let mut pacer = Pacer::new(Duration::from_secs_f64(paced.unwrap_or(self.period)));
        let mut last_status = (start, 0.0_f64);
        // The team side wakes this thread when the coordinator's clock moves.
        let _ = self.out.team_heard.stepping.set(std::thread::current());
        while self.tick < steps {
            self.beat();
            if stop.load(Ordering::Acquire) {
                info!(tick = self.tick, "stop requested");
                break;
            }
            // Set in lock-step only (`SimConfig::follow_team`).
            if let Some(slack) = pacing.follow_team {
                self.follow_team(slack, stop);
            }
            self.send_states(WORLD_MESSAGE + 1 + self.tick)?;
            if self.tick.is_multiple_of(TELEMETRY_EVERY) {
                self.telemetry()?;
            }
            self.hands()?;
            if paced.is_some() {
                pacer.wait();
            }
            self.collect(pacing)?;
            self.step()?;
            self.record_trace()?;
            let now = Instant::now();
            let dt = now - last_status.0;
            if dt >= status_period {
                let rtf = (self.time() - last_status.1) / dt.as_secs_f64();
                self.status(SimRunState::Running, rtf);
                last_status = (now, self.time());
            }
        }
        let wall = start.elapsed();
        info!(
            ticks = self.tick,
            sim_time = self.time(),
            wall_time = wall.as_secs_f64(),
            real_time_factor = self.time() / wall.as_secs_f64().max(1e-9),
            "simulation finished"
        );
        Ok(wall)
    }

    /// Lock-step: waits until this tick's time is within `slack` of how far the
    /// coordinator has decided, parked until the team side hears a newer clock (at most
    /// [`FOLLOW_POLL`] at a time), so that the world runs no further ahead of the team's
    /// answers; not before a `TeamClock` was heard. A clock unchanged for
    /// [`TEAM_PATIENCE`] is given up on: until it moves, the world steps in real time.
    fn follow_team(&mut self, slack: f64, stop: &AtomicBool) {
        let mut started = None;
        loop {
            let bits = self.out.team_heard.bits();
            let heard = f64::from_bits(bits);
            let now = Instant::now();
            if heard.is_nan() {
                // No clock yet: a team may still be starting. In real time until the
                // patience is over, then without a team.
                let since = *self.follow.no_clock_since.get_or_insert(now);
                if now < since + TEAM_START_PATIENCE {
                    self.pace_real_time(now);
                } else if self.follow.paced.take().is_some() {
                    // Paced until now: said once.
                    info!(
                        tick = self.tick,
                        patience_s = TEAM_START_PATIENCE.as_secs_f64(),
                        "no coordinator's clock: stepping without waiting for a team"
                    );
                }
                return;
            }
            let tally = &mut self.follow;
            if tally.last.is_none()
                && let Some(since) = tally.no_clock_since
            {
                let real_time = now.saturating_duration_since(since);
                info!(
                    sim_time = self.plant.time(),
                    heard,
                    real_time_s = real_time.as_secs_f64(),
                    "the coordinator's first clock: following the team"
                );
            }
            let since = match tally.last {
                Some((b, at)) if b == bits => at,
                _ => {
                    tally.last = Some((bits, now));
                    tally.gave_up_on = None;
                    now
                }
            };
            let ahead = self.plant.time() > heard + slack;
            if tally.gave_up_on == Some(bits) {
                // Its coordinator silent: the world runs on as a real one would, in real
                // time, until the clock moves (not racing its team's links meanwhile).
                self.pace_real_time(now);
                break;
            }
            if !ahead || stop.load(Ordering::Acquire) {
                break;
            }
            if now - since > TEAM_PATIENCE {
                tally.given_up += 1;
                tally.gave_up_on = Some(bits);
                tally.paced = None;
                warn!(
                    tick = self.tick,
                    sim_time = self.plant.time(),
                    heard,
                    patience_s = TEAM_PATIENCE.as_secs_f64(),
                    "the team's coordinator has not moved on: stepping in real time until it does"
                );
                break;
            }
            started.get_or_insert(now);
            self.beat();
            std::thread::park_timeout(FOLLOW_POLL);
        }
        if let Some(t) = started {
            self.follow.waited += t.elapsed();
            self.follow.ticks_waited += 1;
        }
    }

    /// Lets this tick go one period after the last one paced so (real time).
    fn pace_real_time(&mut self, now: Instant) {
        let due = self
            .follow
            .paced
            .map_or(now, |t| t + Duration::from_secs_f64(self.period));
        if due > now {
            std::thread::sleep(due - now);
        }
        self.follow.paced = Some(due.max(now));
    }

    /// Each arm's command for the state just sent: waited for (lock-step) or taken as it
    /// is (real time); what the plant steps with until the next.
    fn collect(&mut self, pacing: &Pacing) -> Result<(), SimError> {
        let deadline = Instant::now() + pacing.tick_timeout;
        for i in 0..self.arms.len() {
            let arm = &mut self.arms[i];
            let command = if pacing.lockstep {
                arm.server.wait_command(deadline)
            } else {
                arm.server.poll_command()
            }
            .map_err(|e| SimError::Fci(format!("{}: {e}", arm.id)))?;
            if pacing.lockstep
                && pacing.on_tick_timeout == OnTickTimeout::Fail
                && arm.controlled
                && matches!(command.actuation, Actuation::Torque { fresh: false, .. })
            {
                return Err(SimError::TickTimeout {
                    tick: self.tick,
                    missing: vec![arm.id.to_string()],
                    waited: pacing.tick_timeout,
                });
            }
            self.actuate(i, command)?;
        }
        Ok(())
    }

    /// The torque arm `i` is stepped with for `command`: the client's plus gravity, or its
    /// brakes when no motion runs; a repeated torque counted.
    fn actuate(&mut self, i: usize, command: TickCommand) -> Result<(), SimError> {
        let t = self.time();
        let state = self
            .plant
            .arm(i)
            .map_err(|source| SimError::Plant { time: t, source })?;
        let g = &state.terms().gravity_torque;
        let arm = &mut self.arms[i];
        arm.tau_before.copy_from(&arm.tau);
        match command.actuation {
            Actuation::Torque { tau_J_d, fresh } => {
                arm.brake = None;
                for (j, t) in arm.tau.iter_mut().enumerate() {
                    *t = tau_J_d.get(j).copied().unwrap_or(0.0) + g[j];
                }
                // What the arm was commanded (τ − g), as a real arm would have received it;
                // the brakes below are the robot's own.
                arm.torques.observe(t, &arm.tau, g);
                if fresh {
                    arm.controlled = true;
                    arm.run = 0;
                } else if arm.controlled {
                    arm.run += 1;
                    arm.repeated.total += 1;
                    arm.repeated.longest_run = arm.repeated.longest_run.max(arm.run);
                }
            }
            Actuation::Idle | Actuation::Reflex => {
                if arm.brake.is_none() {
                    if arm.controlled {
                        warn!(arm = %arm.id, tick = self.tick, "no torque control: the brakes hold the arm");
                    }
                    arm.brake = Some(state.q().clone());
                }
                if let Some(q_b) = &arm.brake {
                    let pull = (q_b - state.q()) * BRAKE_OMEGA.powi(2)
                        - state.qdot() * (2.0 * BRAKE_OMEGA);
                    arm.tau = g + &state.terms().mass_matrix * pull;
                }
            }
        }
        Ok(())
    }

    /// The person tires or rests, as in the runner: every `human_period`, driven by the
    /// force its hand carries.
    fn update_humans(&mut self) -> Result<(), SimError> {
        let t = self.time();
        for h in &mut self.humans {
            if t + 1e-9 < h.next_update {
                continue;
            }
            let force = self
                .plant
                .human_wrench(h.plant_index)
                .map_err(|source| SimError::Plant { time: t, source })?
                .fixed_rows::<3>(0)
                .norm();
            h.fraction = h.fatigue.step(t, self.human_period, force);
            self.plant
                .set_human_stiffness(
                    h.plant_index,
                    StiffnessSchedule::Constant(h.stiffness * h.fraction),
                )
                .map_err(|source| SimError::Plant { time: t, source })?;
            h.next_update += self.human_period;
        }
        Ok(())
    }

    fn step(&mut self) -> Result<(), SimError> {
        self.update_humans()?;
        let torques: Vec<DVector<f64>> = self.arms.iter().map(|a| a.tau.clone()).collect();
        let dt = self.period / self.substeps as f64;
        for _ in 0..self.substeps {
            let time = self.plant.time();
            self.plant
                .step(&torques, dt)
                .map_err(|source| SimError::Plant { time, source })?;
        }
        self.tick += 1;
        Ok(())
    }

    /// Every arm's telemetry sample, for the team side.
    fn telemetry(&mut self) -> Result<(), SimError> {
        let t = self.time();
        for i in 0..self.arms.len() {
            let arm = self
                .plant
                .arm(i)
                .map_err(|source| SimError::Plant { time: t, source })?;
            let sample = ArmSample {
                arm: i,
                tick: self.tick,
                sim_time: t,
                q: arm.q().iter().copied().collect(),
                v: arm.qdot().iter().copied().collect(),
                tau_ext: arm.external_joint_torque().iter().copied().collect(),
                repeated_in_a_row: self.arms[i].run,
            };
            Outbound::push(&mut self.out.telemetry, &self.out.dropped, sample);
        }
        Ok(())
    }

    /// Every hand's force, for the human service.
    fn hands(&mut self) -> Result<(), SimError> {
        let t = self.time();
        let reference = self.plant.reference_pose();
        for h in &self.humans {
            let wrench = self
                .plant
                .human_wrench(h.plant_index)
                .map_err(|source| SimError::Plant { time: t, source })?;
            let grasp = reference.act_point(&h.grasp);
            let sample = HandSample {
                human: h.index,
                sim_time: t,
                force: wrench.xyz().to_wire(),
                grasp_point: grasp.to_wire(),
                stiffness_truth: h.stiffness * h.fraction,
            };
            Outbound::push(&mut self.out.hands, &self.out.dropped, sample);
        }
        Ok(())
    }

    /// Part 3: the world frozen at its end, its states streamed at 1 kHz for `linger` or
    /// until no client controls any more (each ends its motion once it hears `finished`).
    pub fn linger(&mut self, linger: Duration) -> Result<(), SimError> {
        self.status(SimRunState::Finished, 0.0);
        let until = Instant::now() + linger;
        let mut pacer = Pacer::new(Duration::from_millis(1));
        let mut message = WORLD_MESSAGE + 1 + self.tick;
        while Instant::now() < until {
            self.beat();
            self.send_states(message)?;
            message += 1;
            if self
                .arms
                .iter()
                .all(|a| a.server.session() != SessionState::Controlling)
            {
                break;
            }
            pacer.wait();
        }
        Ok(())
    }

    /// Per arm, the torques it was stepped with against its limits.
    pub fn arm_torques(&self) -> Vec<ArmTorques> {
        self.arms
            .iter()
            .map(|a| ArmTorques {
                name: a.id.to_string(),
                extremes: a.torques.extremes().clone(),
                limiter: None,
                tank: None,
            })
            .collect()
    }
}

impl Stepper {
    /// Records the plant's deviation now in the trace, if there is one (after a step).
    pub(crate) fn record_trace(&mut self) -> Result<(), SimError> {
        let t = self.plant.time();
        match &mut self.trace {
            Some(w) => w.record(t, &self.plant.deviation(), self.arms.iter().map(|a| &a.tau)),
            None => Ok(()),
        }
    }

    /// Flushes the trace and closes it (idempotent).
    pub(crate) fn finish_trace(&mut self) -> Result<(), SimError> {
        match self.trace.take() {
            Some(w) => w.finish(),
            None => Ok(()),
        }
    }
}
