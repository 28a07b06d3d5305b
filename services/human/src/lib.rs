//! A human partner's stiffness-estimate publisher (docs/architecture.md §Human).
//!
//! The person's translational stiffness K_h is estimated and published as a
//! `PartnerState` (kind `human`) on `dyad/<team>/partner/<id>/state`, so the coordinator
//! can stiffen the robots as the person tires. Two sources:
//!
//! - `model`: the fatigue model the simulator's truth follows
//!   ([`dyad_scenario::fatigue::Fatigue`]), driven by the force measured in the handle
//!   (`HumanWrench.force` on `dyad/sim/<world>/human/<id>/wrench`), plus optional
//!   multiplicative measurement noise from a seeded generator, so estimate and truth may
//!   differ. The force of one wrench message is held until the next (zero-order hold).
//! - `csv`: a replay of a recorded stiffness, rows `t,k` (k·I₃) or `t,kxx,kyy,kzz`,
//!   linearly interpolated, over sim time (driven by the wrench messages) or UNIX time.
//!
//! States are stamped with sim time (or UNIX time for a UNIX-clock replay) at
//! `state_rate`.

mod config;
mod csv;

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Duration;

use dyad_bus::{JsonPublisher, RejectCounters};
use dyad_decide::EstimateSchedule;
use dyad_proto::{
    HeaderSource, HumanWrench, PartnerConfig, PartnerKind, PartnerState, keys, unix_now,
};
use dyad_scenario::fatigue::FatigueEstimate;
use nalgebra::Matrix3;
use tokio::sync::watch;

pub use config::{Clock, HumanConfig, HumanError, Source};
pub use csv::StiffnessTable;

/// What a run did.
#[derive(Clone, Debug, PartialEq)]
pub struct HumanSummary {
    pub states_published: u64,
    pub wrenches_received: u64,
    /// Last published estimate as a fraction of the rested stiffness (trace ratio).
    pub final_fraction: f64,
    /// Refused incoming messages by reason.
    pub rejected: BTreeMap<String, u64>,
}

/// A tiny deterministic generator (xorshift64*) with Box–Muller normals: the noise of
/// one run depends on the seed only.
#[derive(Clone, Debug)]
pub struct Noise {
    state: u64,
    std: f64,
}

impl Noise {
    pub fn new(seed: u64, std: f64) -> Noise {
        // Zero is xorshift's fixed point; mix the seed so nearby seeds differ.
        let state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        Noise { state, std }
    }

    fn uniform(&mut self) -> f64 {
        let mut x = self.state;
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        self.state = x;
        let r = x.wrapping_mul(0x2545_F491_4F6C_DD1D);
        // (0, 1]: 53 random bits.
        ((r >> 11) as f64 + 1.0) / (1u64 << 53) as f64
    }

    /// The multiplicative factor 1 + std·n (n standard normal), never below 0.
    pub fn factor(&mut self) -> f64 {
        if self.std == 0.0 {
            return 1.0;
        }
        let (u1, u2) = (self.uniform(), self.uniform());
        let n = (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos();
        (1.0 + self.std * n).max(0.0)
    }
}

/// The estimate's source, stepped by time.
enum Estimator {
    Model(FatigueEstimate),
    Csv(StiffnessTable),
}

impl Estimator {
    /// The stiffness at `t` (after the force `force` measured at `t`).
    fn at(&mut self, t: f64, force: f64, rested: &Matrix3<f64>) -> Matrix3<f64> {
        match self {
            Estimator::Model(fatigue) => rested * fatigue.at(t, force),
            Estimator::Csv(table) => table.at(t),
        }
    }
}

struct Publisher {
    publisher: JsonPublisher<PartnerState>,
    header: HeaderSource,
    rested: Matrix3<f64>,
    noise: Noise,
    published: u64,
    last_fraction: f64,
}

impl Publisher {
    async fn publish(&mut self, stamp: f64, estimate: &Matrix3<f64>, grasp_point: [f64; 3]) {
        let k = estimate * self.noise.factor();
        let state = dyad_decide::human_state(
            self.header.next(stamp),
            &k,
            &self.rested,
            &nalgebra::Vector3::from(grasp_point),
        );
        match self.publisher.put(&state).await {
            Ok(()) => {
                self.published += 1;
                let tr = self.rested.trace();
                self.last_fraction = if tr > 0.0 { k.trace() / tr } else { 0.0 };
                if self.published == 1 {
                    tracing::info!(
                        stamp,
                        fraction = self.last_fraction,
                        "first stiffness estimate published"
                    );
                }
            }
            Err(e) => tracing::warn!(error = %e, "could not publish the stiffness estimate"),
        }
    }
}

/// Runs the human service until `shutdown` turns true (or its sender is dropped).
pub async fn run(
    config: HumanConfig,
    mut shutdown: watch::Receiver<bool>,
) -> Result<HumanSummary, HumanError> {
    let resolved = config.resolve()?;
    tracing::info!(id = %resolved.id, team = %resolved.team, world = %resolved.world, source = ?config.source, noise = config.noise, seed = config.seed, "human service starting");
    let session = dyad_bus::open_as(&config.zenoh, resolved.id.as_str()).await?;
    let result = serve(&session, &config, resolved, &mut shutdown).await;
    dyad_bus::close(&session).await;
    if let Ok(s) = &result {
        tracing::info!(states = s.states_published, wrenches = s.wrenches_received, final_fraction = s.final_fraction, rejected = ?s.rejected, "human service stopped");
    }
    result
}

/// Serves the person's `PartnerConfig` (a human: identity axes, no gains, never
/// compensates).
async fn serve_config(
    session: &dyad_bus::Session,
    r: &config::Resolved,
    state_rate: f64,
) -> Result<dyad_bus::Served, HumanError> {
    let me = r.id.clone();
    let config_seq = std::sync::atomic::AtomicU64::new(0);
    let served = dyad_bus::serve_json(
        session,
        &keys::query_partner_config(&r.team, &r.id),
        move |_| {
            let seq = config_seq.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            Ok(PartnerConfig {
                header: dyad_proto::Header::new(&me, 0.0, seq),
                kind: PartnerKind::Human,
                controller: "human".into(),
                dof: None,
                base_position: None,
                base_rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
                state_rate,
                nominal_kp: None,
                envelope: None,
                compensates: false,
                weight: 1.0,
            })
        },
    )
    .await?;
    Ok(served)
}

/// The simulator's hand wrenches as they arrive: one older than the newest is refused,
/// the newest grasp point kept, and an estimate is due on the multiples of the period
/// of sim time ([`EstimateSchedule`]).
struct Hand {
    received: u64,
    last_sim_time: Option<f64>,
    grasp_point: Option<[f64; 3]>,
    schedule: EstimateSchedule,
}

impl Hand {
    fn new(period: f64, grasp_point: Option<[f64; 3]>) -> Self {
        Self {
            received: 0,
            last_sim_time: None,
            grasp_point,
            schedule: EstimateSchedule::new(period),
        }
    }

    /// The wrench's time (s) and |force| (N), and whether an estimate is due; `None` if
    /// refused as stale.
    fn on_wrench(
        &mut self,
        w: &HumanWrench,
        counters: &RejectCounters,
    ) -> Option<(f64, f64, bool)> {
        self.received += 1;
        if self.received == 1 {
            tracing::info!(sim_time = w.sim_time, "first hand wrench");
        }
        if self.last_sim_time.is_some_and(|t0| w.sim_time < t0) {
            tracing::warn!(sim_time = w.sim_time, previous = ?self.last_sim_time, "hand wrench older than the previous one: ignored");
            counters.record(dyad_proto::RejectReason::Stale);
            return None;
        }
        self.last_sim_time = Some(w.sim_time);
        self.grasp_point = Some(w.grasp_point);
        let force = nalgebra::Vector3::from(w.force).norm();
        Some((w.sim_time, force, self.schedule.due(w.sim_time)))
    }
}

fn watchdog(
    session: &dyad_bus::Session,
    config: &HumanConfig,
    r: &config::Resolved,
    clock: Arc<std::sync::atomic::AtomicU64>,
) -> Result<dyad_bus::Watchdog, HumanError> {
    dyad_bus::Watchdog::with_events(
        "estimate",
        Duration::from_secs_f64(config.watchdog)
            .max(Duration::from_secs_f64(2.0 / config.state_rate)),
        session,
        keys::events(&r.team),
        &r.id,
        clock,
    )
    .map_err(|e| HumanError::Invalid {
        field: "watchdog",
        message: format!("cannot start its thread: {e}"),
    })
}

async fn serve(
    session: &dyad_bus::Session,
    config: &HumanConfig,
    r: config::Resolved,
    shutdown: &mut watch::Receiver<bool>,
) -> Result<HumanSummary, HumanError> {
    let counters = Arc::new(RejectCounters::new());
    let _token = dyad_bus::declare_alive(session, &r.team, &r.id).await?;
    let _queryable = serve_config(session, &r, config.state_rate).await?;
    let mut publisher = state_publisher(session, config, &r).await?;
    let mut estimator = match r.table.clone() {
        Some(table) => Estimator::Csv(table),
        None => Estimator::Model(FatigueEstimate::new(r.fatigue.clone())),
    };
    let mut wrenches = dyad_bus::subscribe_with::<HumanWrench>(
        session,
        &keys::human_wrench(&r.world, &r.id),
        dyad_bus::SubscribeOptions::new(counters.clone()).budget(
            config.budgets.control(),
            Arc::new(dyad_bus::FloodLog::new()),
        ),
    )
    .await?;
    let clock = Arc::new(std::sync::atomic::AtomicU64::new(0.0_f64.to_bits()));
    let watchdog = watchdog(session, config, &r, clock.clone())?;
    let period = 1.0 / config.state_rate;
    let unix_clock = matches!(config.source, Source::Csv) && config.csv_clock == Clock::Unix;
    let mut timer = tokio::time::interval(Duration::from_secs_f64(period));
    timer.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut hand = Hand::new(period, config.grasp_point);
    if *shutdown.borrow() {
        return Ok(summary(&publisher, hand.received, &counters));
    }
    loop {
        watchdog.beat();
        if let Some(t) = hand.last_sim_time {
            clock.store(t.to_bits(), std::sync::atomic::Ordering::Relaxed);
        }
        tokio::select! {
            biased;
            changed = shutdown.changed() => {
                if changed.is_err() || *shutdown.borrow() {
                    tracing::info!("shutdown requested");
                    break;
                }
            }
            w = wrenches.recv() => {
                let Some(w) = w else {
                    tracing::warn!("wrench subscription closed: stopping");
                    break;
                };
                let Some((t, force, due)) = hand.on_wrench(&w.msg, &counters) else {
                    continue;
                };
                if unix_clock {
                    continue;
                }
                let k = estimator.at(t, force, &r.rested);
                if due {
                    publisher.publish(t, &k, w.msg.grasp_point).await;
                }
            }
            _ = timer.tick(), if unix_clock => {
                let Some(p) = hand.grasp_point else {
                    continue;
                };
                let t = unix_now();
                let k = estimator.at(t, 0.0, &r.rested);
                publisher.publish(t, &k, p).await;
            }
        }
    }
    Ok(summary(&publisher, hand.received, &counters))
}

/// The person's state publisher on its partner-state key, from its rested stiffness.
async fn state_publisher(
    session: &dyad_bus::Session,
    config: &HumanConfig,
    r: &config::Resolved,
) -> Result<Publisher, HumanError> {
    Ok(Publisher {
        publisher: JsonPublisher::declare(session, keys::partner_state(&r.team, &r.id)).await?,
        header: HeaderSource::new(r.id.clone()),
        rested: r.rested,
        noise: Noise::new(config.seed, config.noise),
        published: 0,
        last_fraction: 1.0,
    })
}

fn summary(p: &Publisher, received: u64, counters: &RejectCounters) -> HumanSummary {
    HumanSummary {
        states_published: p.published,
        wrenches_received: received,
        final_fraction: p.last_fraction,
        rejected: counters
            .snapshot()
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_seeded_and_centred() {
        let mut a = Noise::new(7, 0.05);
        let mut b = Noise::new(7, 0.05);
        let xs: Vec<f64> = (0..20000).map(|_| a.factor()).collect();
        let ys: Vec<f64> = (0..20000).map(|_| b.factor()).collect();
        assert_eq!(xs, ys);
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / xs.len() as f64;
        assert!((mean - 1.0).abs() < 2e-3, "{mean}");
        assert!((var.sqrt() - 0.05).abs() < 2e-3, "{}", var.sqrt());
        assert_ne!(Noise::new(8, 0.05).factor(), Noise::new(7, 0.05).factor());
        assert_eq!(Noise::new(1, 0.0).factor(), 1.0);
    }
}
