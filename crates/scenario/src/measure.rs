//! How a run is measured, offline and over the network alike: the phases of a scenario,
//! each phase's deviation (the mean of its last [`PHASE_AVERAGE`]) and the excursions of
//! its gain events, from samples (t, δ) of the reference point's deviation every
//! [`TRACE_PERIOD`] of sim time.

use serde::Serialize;

use crate::file::{EventSpec, ScenarioFile};

/// How long the end of a phase is averaged over (s).
pub const PHASE_AVERAGE: f64 = 0.1;
/// Interval of the recorded trace (s).
pub const TRACE_PERIOD: f64 = 0.005;

/// A gain event and how far the load moved while it happened.
#[derive(Clone, Debug, Serialize)]
pub struct EventRecord {
    pub at: f64,
    pub robot: String,
    pub duration: f64,
    /// Largest ‖δ(t) − δ(before)‖ from the event to the end of its phase (m).
    pub max_excursion: f64,
}

/// Tolerance on instants (s): sample times are sums of steps.
pub const TIME_TOLERANCE: f64 = 1e-9;

/// The instants that end a phase (s): every load and gain-event time inside
/// (0, duration), then the duration; sorted, those closer than 1 ns merged. Phase i runs
/// from boundary i − 1 (0 for the first) to boundary i.
pub fn phase_boundaries(file: &ScenarioFile) -> Vec<f64> {
    let mut boundaries: Vec<f64> = file
        .loads
        .iter()
        .map(|l| l.at)
        .chain(file.events.iter().map(|e| e.at))
        .filter(|&t| t > 0.0 && t < file.duration)
        .collect();
    boundaries.push(file.duration);
    boundaries.sort_by(f64::total_cmp);
    boundaries.dedup_by(|a, b| (*a - *b).abs() < TIME_TOLERANCE);
    boundaries
}

/// ‖a − b‖ of two deviations (m).
pub fn dist(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// The deviation of the last sample at or before `t` (the first sample if none is):
/// the deviation just before something that happens at `t` acts.
pub fn sample_at(samples: &[(f64, [f64; 3])], t: f64) -> Option<[f64; 3]> {
    let n = samples.partition_point(|(ts, _)| *ts <= t + TIME_TOLERANCE);
    samples.get(n.saturating_sub(1)).map(|(_, d)| *d)
}

/// The largest ‖δ(t) − `before`‖ over the samples with `from` < t ≤ `to` (m).
fn excursion(samples: &[(f64, [f64; 3])], before: &[f64; 3], from: f64, to: f64) -> f64 {
    samples
        .iter()
        .filter(|(t, _)| *t > from + TIME_TOLERANCE && *t <= to + TIME_TOLERANCE)
        .map(|(_, d)| dist(d, before))
        .fold(0.0, f64::max)
}

/// How far the load moved while each gain event happened: for every event before the
/// last boundary, in time order, the largest ‖δ(t) − δ(before)‖ from the event to the end
/// of its phase (m), δ(before) the last sample at or before the event time — the
/// deviation just before the event acts. `samples` are (t, δ) in time order (s; m, world
/// axes), such as the runner's every control period or the simulator's trace.
pub fn event_excursions(
    events: &[EventSpec],
    boundaries: &[f64],
    samples: &[(f64, [f64; 3])],
) -> Vec<EventRecord> {
    let end = boundaries.last().copied().unwrap_or(0.0);
    let mut events: Vec<&EventSpec> = events
        .iter()
        .filter(|e| e.at < end - TIME_TOLERANCE)
        .collect();
    events.sort_by(|a, b| a.at.total_cmp(&b.at));
    events
        .into_iter()
        .map(|e| {
            let phase_end = boundaries
                .iter()
                .copied()
                .find(|&b| b > e.at + TIME_TOLERANCE)
                .unwrap_or(end);
            let max_excursion = sample_at(samples, e.at)
                .map_or(0.0, |before| excursion(samples, &before, e.at, phase_end));
            EventRecord {
                at: e.at,
                robot: e.robot.clone(),
                duration: e.duration,
                max_excursion,
            }
        })
        .collect()
}

/// How far the load moved within each phase: the largest ‖δ(t) − δ(from)‖ over the
/// samples in (from, to] of phase i (m), δ(from) the last sample at or before its start.
/// Unlike [`event_excursions`] it sees phases without an event, such as a human tiring.
pub fn phase_excursions(boundaries: &[f64], samples: &[(f64, [f64; 3])]) -> Vec<f64> {
    let mut from = 0.0;
    boundaries
        .iter()
        .map(|&to| {
            let e = sample_at(samples, from)
                .map_or(0.0, |before| excursion(samples, &before, from, to));
            from = to;
            e
        })
        .collect()
}

/// Each phase's deviation as reported: the mean of the samples in the last
/// [`PHASE_AVERAGE`] of the phase (m); `None` for a phase without one. The offline runner
/// and `dyad demo` both average the trace (every [`TRACE_PERIOD`] of sim time), so the
/// same motion gives the same figure.
pub fn phase_means(boundaries: &[f64], samples: &[(f64, [f64; 3])]) -> Vec<Option<[f64; 3]>> {
    boundaries
        .iter()
        .map(|&end| {
            let window: Vec<&[f64; 3]> = samples
                .iter()
                .filter(|(t, _)| {
                    *t > end - PHASE_AVERAGE - TIME_TOLERANCE && *t <= end + TIME_TOLERANCE
                })
                .map(|(_, d)| d)
                .collect();
            let n = window.len() as f64;
            (!window.is_empty())
                .then(|| [0, 1, 2].map(|k| window.iter().map(|d| d[k]).sum::<f64>() / n))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::file::GainSpec;

    fn event(at: f64) -> EventSpec {
        EventSpec {
            at,
            robot: "left".into(),
            kp: GainSpec::Scalar(250.0),
            duration: 0.0,
            announced: true,
        }
    }

    /// δ_z = −1 mm after 0.3 s (a load), then after 2 s a dip to −3 mm that comes back
    /// to −2 mm; sampled every 5 ms from 0 to 4 s (a sample at an instant is the state
    /// before what happens at it acts).
    fn samples() -> Vec<(f64, [f64; 3])> {
        (0..=800)
            .map(|k| {
                let t = k as f64 * 0.005;
                let z = if t < 0.3 + 1e-9 {
                    0.0
                } else if t <= 2.0 + 1e-9 {
                    -1e-3
                } else if t < 2.5 {
                    -3e-3
                } else {
                    -2e-3
                };
                (t, [0.0, 0.0, z])
            })
            .collect()
    }

    #[test]
    fn excursions_are_measured_from_just_before_to_the_phase_end() {
        let boundaries = [0.3, 2.0, 4.0];
        let s = samples();
        // Two events at once get the same record; one at the end never acts.
        let events = [event(2.0), event(4.0), event(2.0)];
        let records = event_excursions(&events, &boundaries, &s);
        assert_eq!(records.len(), 2);
        for r in &records {
            assert_eq!(r.at, 2.0);
            assert!((r.max_excursion - 2e-3).abs() < 1e-15, "{r:?}");
        }
        let phases = phase_excursions(&boundaries, &s);
        assert_eq!(phases.len(), 3);
        assert_eq!(phases[0], 0.0, "nothing moves before the load");
        assert!((phases[1] - 1e-3).abs() < 1e-15, "{phases:?}");
        assert!((phases[2] - 2e-3).abs() < 1e-15, "{phases:?}");
        assert!(
            event_excursions(&events, &boundaries, &[])
                .iter()
                .all(|r| r.max_excursion == 0.0)
        );
        // Each phase's deviation: the mean of its last 100 ms.
        let means = phase_means(&boundaries, &s);
        for (mean, z) in means.iter().zip([0.0, -1e-3, -2e-3]) {
            let m = mean.expect("a mean");
            assert!((m[2] - z).abs() < 1e-15 && m[0] == 0.0, "{m:?} vs {z}");
        }
        assert_eq!(phase_means(&boundaries, &[]), vec![None; 3]);
    }
}
