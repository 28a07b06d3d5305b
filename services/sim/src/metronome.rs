//! The simulator's wall clock in real time: tick k at `start + k · period`, kept by a
//! thread of its own that sleeps to each instant.
//!
//! Why not `tokio::time::interval`: tokio's timer wheel has a resolution of 1 ms, so a
//! 1 ms interval fires anywhere in 1–2 ms and then catches up with ticks a few µs apart.
//! A tick right after its predecessor leaves the agents no time to answer, and its torque
//! is repeated: 42 % of the two-Panda demo's ticks were (`dyad demo --insecure`), where a
//! Franka's FCI ticks at 1 kHz to within microseconds. `std::thread::sleep` is a
//! high-resolution timer on Linux (50 µs of timer slack by default).

use std::sync::mpsc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tokio::sync::watch;

/// Ticks every `period` of wall time from its start; a tick the simulator is late for is
/// taken at once (so sim time stays wall time, as tokio's `MissedTickBehavior::Burst`).
pub struct Metronome {
    ticks: watch::Receiver<u64>,
    taken: u64,
    stop: Option<mpsc::Sender<()>>,
    thread: Option<JoinHandle<()>>,
}

impl Metronome {
    /// Starts the clock: its first tick is one `period` from now.
    pub fn start(period: Duration) -> std::io::Result<Metronome> {
        let (tx, ticks) = watch::channel(0_u64);
        let (stop, stopped) = mpsc::channel::<()>();
        let start = Instant::now();
        let thread = std::thread::Builder::new()
            .name("sim-metronome".into())
            .spawn(move || {
                for k in 1_u64.. {
                    let at = start + period.saturating_mul(u32::try_from(k).unwrap_or(u32::MAX));
                    // Sleeps to the instant; a stop request (or the Metronome dropped) ends it.
                    match stopped.recv_timeout(at.saturating_duration_since(Instant::now())) {
                        Err(mpsc::RecvTimeoutError::Timeout) => {}
                        Ok(()) | Err(mpsc::RecvTimeoutError::Disconnected) => return,
                    }
                    if tx.send(k).is_err() {
                        return;
                    }
                }
            })?;
        Ok(Metronome {
            ticks,
            taken: 0,
            stop: Some(stop),
            thread: Some(thread),
        })
    }

    /// Waits for the next tick not yet taken.
    pub async fn tick(&mut self) {
        self.taken += 1;
        let due = self.taken;
        // Err only if the thread ended, which it does only when this is dropped.
        let _ = self.ticks.wait_for(|&k| k >= due).await;
    }

    /// Ticks the clock has struck that were not yet taken: how far the taker is behind.
    #[cfg(test)]
    fn behind(&self) -> u64 {
        self.ticks.borrow().saturating_sub(self.taken)
    }
}

impl Drop for Metronome {
    fn drop(&mut self) {
        drop(self.stop.take());
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Tick k is never struck before `k · period` from the start, and ticks the taker
    /// was late for are still there to take (none is lost).
    #[tokio::test(flavor = "current_thread")]
    async fn no_tick_is_early_and_none_missed_is_lost() {
        let period = Duration::from_millis(2);
        let t0 = Instant::now();
        let mut m = Metronome::start(period).expect("thread");
        for k in 1..=5_u32 {
            m.tick().await;
            assert!(t0.elapsed() >= k * period, "tick {k} came early");
        }
        // Not taking ticks for a while: they accumulate.
        let end = Instant::now() + Duration::from_secs(10);
        while m.behind() < 3 && Instant::now() < end {
            std::thread::sleep(period);
        }
        let behind = m.behind();
        assert!(behind >= 3, "the clock stopped: {behind} ticks behind");
        for _ in 0..behind {
            m.tick().await;
        }
        assert_eq!(m.taken, 5 + behind);
        assert!(t0.elapsed() >= u32::try_from(m.taken).expect("few") * period);
    }
}
