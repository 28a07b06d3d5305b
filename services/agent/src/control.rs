//! The arm's control loop on a thread of its own that owns the robot link
//! (docs/architecture.md §Agent): no Zenoh, tokio, JSON, logging, lock or allocation on
//! the tick path. It trades with the team side through wait-free buffers only:
//!
//! - admitted gain commands in, a bounded single-producer single-consumer queue (`rtrb`),
//!   drained at each tick boundary;
//! - the arm's [`ArmSnapshot`] out, a triple buffer (`triple_buffer`, written in place,
//!   the team side reads the newest), and a second one written only when the doorbell
//!   rings, which the published states are made from: the loop's at the state rate's
//!   ticks (and at its news), however late the team side reads it;
//! - the loop's [`LoopEvent`]s out, a bounded queue: full, the event is dropped and
//!   counted, the loop never waits;
//! - a doorbell (an `eventfd`: one non-blocking `write` syscall) that wakes the team side
//!   when there is something to tell — an event, a gain change — and at the state rate.
//!
//! (The robot link itself is franka-rs's, whose UDP socket keeps the last peer behind an
//! uncontended mutex that only this thread takes.)

use std::io;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Instant;

use dyad_decide::{Apply, ArmLoop, ArmSnapshot, EventSink, LoopEvent};
use nalgebra::DVector;

use crate::link::{JointSample, LinkError, RobotLink};

/// Admitted commands that may wait for a tick boundary.
pub const INPUT_CAPACITY: usize = 16;
/// Loop events that may wait for the team side.
pub const EVENT_CAPACITY: usize = 64;

/// Wakes the team side: the write end of an `eventfd`.
#[derive(Clone)]
pub struct Ringer(Arc<OwnedFd>);

impl Ringer {
    /// One non-blocking write; a full counter (the team side has not read) is already a
    /// ring, so its `EAGAIN` is no loss.
    pub fn ring(&self) {
        let one: u64 = 1;
        // SAFETY: writes 8 bytes from a live u64 to an eventfd this struct keeps open.
        unsafe {
            libc::write(
                self.0.as_raw_fd(),
                (&one as *const u64).cast(),
                std::mem::size_of::<u64>(),
            );
        }
    }
}

/// The read end: awaited by the team side's runtime.
pub struct Bell(tokio::io::unix::AsyncFd<Arc<OwnedFd>>);

impl Bell {
    /// Waits until rung (once per ring or more).
    pub async fn wait(&self) -> io::Result<()> {
        loop {
            let mut guard = self.0.readable().await?;
            let mut count: u64 = 0;
            // SAFETY: reads 8 bytes into a live u64 from the eventfd this struct keeps open.
            let n = unsafe {
                libc::read(
                    self.0.as_raw_fd(),
                    (&mut count as *mut u64).cast(),
                    std::mem::size_of::<u64>(),
                )
            };
            if n == 8 {
                return Ok(());
            }
            let e = io::Error::last_os_error();
            if e.kind() != io::ErrorKind::WouldBlock {
                return Err(e);
            }
            guard.clear_ready();
        }
    }
}

/// A doorbell: an `eventfd` (non-blocking, close-on-exec) and its two ends. Call from
/// within the team side's runtime.
pub fn doorbell() -> io::Result<(Ringer, Bell)> {
    // SAFETY: eventfd returns a new descriptor or −1.
    let fd = unsafe { libc::eventfd(0, libc::EFD_NONBLOCK | libc::EFD_CLOEXEC) };
    if fd < 0 {
        return Err(io::Error::last_os_error());
    }
    // SAFETY: fd is a fresh descriptor owned by nothing else.
    let fd = Arc::new(unsafe { OwnedFd::from_raw_fd(fd) });
    // SAFETY: the Arc keeps the descriptor open for as long as the AsyncFd holds it.
    let bell = unsafe {
        tokio::io::unix::AsyncFd::register_with_interest(fd.clone(), tokio::io::Interest::READABLE)
    }
    .map_err(|e| io::Error::other(e.to_string()))?;
    Ok((Ringer(fd), Bell(bell)))
}

/// The commands libfranka's `control_command_success_rate` covers.
const SUCCESS_WINDOW: u64 = 100;

/// What both sides read and the loop writes, as atomics.
#[derive(Default)]
pub struct LoopStats {
    /// The team side asks the loop to finish the motion and return.
    pub stop: AtomicBool,
    /// Ticks answered, and the robot clock of the last (f64 bits, s; shared with the
    /// config queryable and the watchdog's events).
    pub ticks: AtomicU64,
    pub clock: Arc<AtomicU64>,
    /// Longest state → torque path (ns).
    pub max_cycle_ns: AtomicU64,
    /// Events dropped on a full queue, commands the loop never saw.
    pub events_dropped: AtomicU64,
    /// The lowest control command success rate the robot reported once its window of 100
    /// commands was full (f64 bits; 1 until then).
    pub min_success_rate: AtomicU64,
}

/// The loop's ends of the buffers.
pub struct LoopSide {
    pub inputs: rtrb::Consumer<Apply>,
    events: rtrb::Producer<LoopEvent>,
    snapshots: triple_buffer::Input<ArmSnapshot>,
    /// The snapshot of the last tick the doorbell rang on.
    rung: triple_buffer::Input<ArmSnapshot>,
    ringer: Ringer,
    pub stats: Arc<LoopStats>,
}

impl LoopSide {
    /// Wakes the team side.
    pub fn ring(&self) {
        self.ringer.ring();
    }
}

/// The team side's ends.
pub struct TeamSide {
    pub inputs: rtrb::Producer<Apply>,
    pub events: rtrb::Consumer<LoopEvent>,
    pub snapshots: triple_buffer::Output<ArmSnapshot>,
    /// The snapshot of the last tick the doorbell rang on: what a published state is
    /// made from.
    pub rung: triple_buffer::Output<ArmSnapshot>,
    pub bell: Bell,
    pub stats: Arc<LoopStats>,
}

/// The buffers between a loop and its team side, the snapshot slots sized like `initial`.
/// Call from within the team side's runtime (the doorbell registers with it).
pub fn channels(initial: &ArmSnapshot) -> io::Result<(LoopSide, TeamSide)> {
    let (ringer, bell) = doorbell()?;
    let (inputs_tx, inputs_rx) = rtrb::RingBuffer::new(INPUT_CAPACITY);
    let (events_tx, events_rx) = rtrb::RingBuffer::new(EVENT_CAPACITY);
    let (snap_in, snap_out) = triple_buffer::triple_buffer(initial);
    let (rung_in, rung_out) = triple_buffer::triple_buffer(initial);
    let stats = Arc::new(LoopStats {
        min_success_rate: AtomicU64::new(1.0_f64.to_bits()),
        ..LoopStats::default()
    });
    Ok((
        LoopSide {
            inputs: inputs_rx,
            events: events_tx,
            snapshots: snap_in,
            rung: rung_in,
            ringer,
            stats: stats.clone(),
        },
        TeamSide {
            inputs: inputs_tx,
            events: events_rx,
            snapshots: snap_out,
            rung: rung_out,
            bell,
            stats,
        },
    ))
}

/// The loop's event sink: pushes, or drops and counts.
struct QueueSink<'a> {
    queue: &'a mut rtrb::Producer<LoopEvent>,
    dropped: &'a AtomicU64,
    pushed: bool,
}

impl EventSink for QueueSink<'_> {
    fn push(&mut self, event: LoopEvent) {
        self.pushed = true;
        if self.queue.push(event).is_err() {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// How the loop ended.
#[derive(Clone, Debug, PartialEq)]
pub enum LoopEnd {
    /// Asked to stop: the motion finished cleanly.
    Stopped,
    /// The robot ended the motion (its states stopped for good).
    RobotEnded,
    /// The robot stopped the motion or the link failed: the arm is in its safe hold.
    Link(LinkError),
    /// The controller failed (e.g. a singular configuration): the motion was finished.
    Controller(String),
}

/// The loop's last word when the motion ended under it: the snapshot of the last state it
/// read, with the hold engaged, and the doorbell.
fn held(arm: &ArmLoop, sample: &JointSample, tau: &DVector<f64>, side: &mut LoopSide) {
    publish_snapshot(arm, sample, tau, &mut side.snapshots);
    publish_snapshot(arm, sample, tau, &mut side.rung);
    side.ringer.ring();
}

/// Runs `arm` on `link` until asked to stop or the robot ends: every state answered with
/// a torque at once, then the snapshot and the events for the team side; the doorbell
/// rung, with the state's snapshot, on news and every `ring_every` ticks; `beat` (the
/// watchdog's: an atomic store) after every tick.
pub fn run_loop(
    link: &mut impl RobotLink,
    arm: &mut ArmLoop,
    side: &mut LoopSide,
    ring_every: u64,
    beat: &dyn Fn(),
) -> LoopEnd {
    let dof = arm.controller().model().nq();
    let mut sample = JointSample::new(dof);
    let mut tau = DVector::zeros(dof);
    let zero = DVector::zeros(dof);
    let ring_every = ring_every.max(1);
    loop {
        if side.stats.stop.load(Ordering::Acquire) {
            return match link.finish() {
                Ok(()) => LoopEnd::Stopped,
                Err(e) => LoopEnd::Link(e),
            };
        }
        let mut sink = QueueSink {
            queue: &mut side.events,
            dropped: &side.stats.events_dropped,
            pushed: false,
        };
        match link.next_state(&mut sample) {
            Ok(true) => {}
            Ok(false) => return LoopEnd::RobotEnded,
            Err(e) => {
                arm.engage_hold(sample.time, &mut sink);
                held(arm, &sample, &tau, side);
                return LoopEnd::Link(e);
            }
        }
        let started = Instant::now();
        let now = sample.time;
        let mut changed = false;
        let ticked = arm.on_tick(sample.tick, sample.repeated_in_a_row, now, &mut sink);
        while let Ok(a) = side.inputs.pop() {
            changed |= arm.apply(&a, now, &mut sink);
        }
        if sample.holds {
            arm.robot_holds(&sample.tau_j_d);
        }
        let cycled =
            ticked.and_then(|()| arm.cycle(now, &sample.q, &sample.v, &mut tau, &mut sink));
        match cycled {
            Ok(c) => changed |= c,
            Err(e) => {
                arm.engage_hold(now, &mut sink);
                held(arm, &sample, &tau, side);
                // No torque for this state: end the motion, the robot holds.
                let _ = link.finish();
                return LoopEnd::Controller(e.to_string());
            }
        }
        let gravity = arm
            .controller()
            .last_terms()
            .map_or(&zero, |t| &t.gravity_torque);
        if let Err(e) = link.send(&tau, gravity) {
            arm.engage_hold(now, &mut sink);
            held(arm, &sample, &tau, side);
            return LoopEnd::Link(e);
        }
        publish_snapshot(arm, &sample, &tau, &mut side.snapshots);
        record_tick(&side.stats, &sample, started);
        beat();
        if sink.pushed || changed || sample.tick.is_multiple_of(ring_every) {
            // The state of this tick, however late the team side reads it (a lock-step
            // world steps on meanwhile), as the offline runner's states are. Made from
            // the newest snapshot, a team side that woke late published a later tick's:
            // the likely cause of two-pandas-weave's announced steps planned 10 ms after
            // the offline runner's, 0.044 µm from it (2 of 4 runs beside a busy loop,
            // tests/multiprocess/agreement.rs).
            publish_snapshot(arm, &sample, &tau, &mut side.rung);
            side.ringer.ring();
        }
    }
}

/// The arm's snapshot of this tick, published for the team side (lock-free, no
/// allocation).
fn publish_snapshot(
    arm: &ArmLoop,
    sample: &JointSample,
    tau: &DVector<f64>,
    snapshots: &mut triple_buffer::Input<ArmSnapshot>,
) {
    arm.snapshot(
        sample.tick,
        sample.time,
        &sample.q,
        &sample.v,
        &sample.tau_ext,
        tau,
        snapshots.input_buffer_mut(),
    );
    snapshots.publish();
}

/// The tick's figures for the summary: its duration since `started`, the robot's clock,
/// the ticks answered, and the lowest control success rate the robot reported.
fn record_tick(stats: &LoopStats, sample: &JointSample, started: Instant) {
    let took = u64::try_from(started.elapsed().as_nanos()).unwrap_or(u64::MAX);
    stats.max_cycle_ns.fetch_max(took, Ordering::Relaxed);
    stats.clock.store(sample.time.to_bits(), Ordering::Relaxed);
    let answered = stats.ticks.fetch_add(1, Ordering::Release);
    // libfranka's rate covers the last 100 commands: counted once that many went.
    if answered >= SUCCESS_WINDOW {
        let lowest = f64::from_bits(stats.min_success_rate.load(Ordering::Relaxed));
        if sample.success_rate < lowest {
            stats
                .min_success_rate
                .store(sample.success_rate.to_bits(), Ordering::Relaxed);
        }
    }
}
