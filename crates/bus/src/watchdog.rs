//! A watchdog for a service's loop: the loop beats on every pass; a thread of its own
//! notices when no beat came for longer than the limit — the loop is wedged, starved or
//! blocked — and reports it (a log line and whatever the service does with the report,
//! e.g. a `watchdog` event), once per stall, and again when the loop runs again.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use dyad_proto::{Event, EventKind, HeaderSource, Id};

/// What the watchdog saw.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Stall {
    /// No beat for `stalled` (longer than the limit).
    Stalled { stalled: Duration, limit: Duration },
    /// Beating again after a stall of `stalled`.
    Recovered { stalled: Duration },
}

struct Shared {
    start: Instant,
    /// Time of the last beat, µs since `start`.
    last_beat_us: AtomicU64,
    stop: AtomicBool,
}

/// The loop's side of a watchdog; stops the watching thread when dropped.
pub struct Watchdog {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
}

impl Watchdog {
    /// Watches a loop named `name` that must beat at least every `limit`; `report` runs
    /// on the watchdog's thread (it must not wait on the loop it watches).
    pub fn start(
        name: &str,
        limit: Duration,
        report: impl Fn(Stall) + Send + 'static,
    ) -> std::io::Result<Watchdog> {
        let shared = Arc::new(Shared {
            start: Instant::now(),
            last_beat_us: AtomicU64::new(0),
            stop: AtomicBool::new(false),
        });
        let watched = shared.clone();
        let loop_name = name.to_string();
        // Checked four times per limit: a stall is seen within 1.25 × limit.
        let period = (limit / 4).max(Duration::from_millis(1));
        let thread = std::thread::Builder::new()
            .name(format!("watchdog-{name}"))
            .spawn(move || {
                let mut stalled_since: Option<Duration> = None;
                while !watched.stop.load(Ordering::Acquire) {
                    std::thread::sleep(period);
                    let now = watched.start.elapsed();
                    let last = Duration::from_micros(watched.last_beat_us.load(Ordering::Acquire));
                    let quiet = now.saturating_sub(last);
                    match stalled_since {
                        None if quiet > limit => {
                            stalled_since = Some(last);
                            tracing::error!(
                                loop_name,
                                stalled_ms = quiet.as_millis() as u64,
                                limit_ms = limit.as_millis() as u64,
                                "watchdog: the loop has not run"
                            );
                            report(Stall::Stalled {
                                stalled: quiet,
                                limit,
                            });
                        }
                        Some(since) if last > since => {
                            stalled_since = None;
                            let stalled = last.saturating_sub(since);
                            tracing::warn!(
                                loop_name,
                                stalled_ms = stalled.as_millis() as u64,
                                "watchdog: the loop runs again"
                            );
                            report(Stall::Recovered { stalled });
                        }
                        _ => {}
                    }
                }
            })?;
        Ok(Watchdog {
            shared,
            thread: Some(thread),
        })
    }

    /// A watchdog whose reports are also `watchdog` events on `events_key`, sent by `id`
    /// and stamped with `clock` (the service's clock, f64 bits: sim time when simulated).
    pub fn with_events(
        name: &str,
        limit: Duration,
        session: &zenoh::Session,
        events_key: String,
        id: &Id,
        clock: Arc<AtomicU64>,
    ) -> std::io::Result<Watchdog> {
        let session = session.clone();
        let headers = std::sync::Mutex::new(HeaderSource::new(id.clone()));
        let sender = id.to_string();
        let loop_name = name.to_string();
        Watchdog::start(name, limit, move |stall| {
            let now = f64::from_bits(clock.load(Ordering::Relaxed));
            let header = headers.lock().unwrap_or_else(|e| e.into_inner()).next(now);
            let (message, data) = match stall {
                Stall::Stalled { stalled, limit } => (
                    format!(
                        "{sender}: its {loop_name} loop has not run for {:.3} s",
                        stalled.as_secs_f64()
                    ),
                    serde_json::json!({ "loop": loop_name, "stalled_s": stalled.as_secs_f64(), "limit_s": limit.as_secs_f64() }),
                ),
                Stall::Recovered { stalled } => (
                    format!(
                        "{sender}: its {loop_name} loop runs again after {:.3} s",
                        stalled.as_secs_f64()
                    ),
                    serde_json::json!({ "loop": loop_name, "stalled_s": stalled.as_secs_f64(), "recovered": true }),
                ),
            };
            let event = Event {
                header,
                kind: EventKind::Watchdog,
                partner: Some(sender.clone()),
                message,
                data: Some(data),
            };
            if let Err(e) = crate::put_json_wait(&session, &events_key, &event) {
                tracing::warn!(error = %e, "could not publish the watchdog event");
            }
        })
    }

    /// The loop ran.
    pub fn beat(&self) {
        let us = u64::try_from(self.shared.start.elapsed().as_micros()).unwrap_or(u64::MAX);
        self.shared.last_beat_us.store(us, Ordering::Release);
    }
}

impl Drop for Watchdog {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Mutex;

    #[test]
    fn a_stall_is_reported_once_and_so_is_the_recovery() {
        let seen = Arc::new(Mutex::new(Vec::new()));
        let log = seen.clone();
        let limit = Duration::from_millis(250);
        let dog = Watchdog::start("test", limit, move |s| log.lock().unwrap().push(s)).unwrap();
        let beat_for = |d: Duration| {
            let end = Instant::now() + d;
            while Instant::now() < end {
                dog.beat();
                std::thread::sleep(Duration::from_millis(2));
            }
        };
        beat_for(Duration::from_millis(300));
        assert!(
            seen.lock().unwrap().is_empty(),
            "a beating loop is not reported"
        );
        std::thread::sleep(Duration::from_millis(1000));
        beat_for(Duration::from_millis(300));
        let seen = seen.lock().unwrap().clone();
        assert_eq!(seen.len(), 2, "{seen:?}");
        assert!(matches!(seen[0], Stall::Stalled { stalled, .. } if stalled > limit));
        assert!(
            matches!(seen[1], Stall::Recovered { stalled } if stalled >= Duration::from_millis(900))
        );
    }
}
