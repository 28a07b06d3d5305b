//! Which coordinator an agent takes gain commands from: only the one it sees alive — its
//! liveliness token on `dyad/<team>/alive/<coordinator>` present and its `TeamStatus`
//! naming the epoch — and only commands of that epoch. A first command is not "newer
//! than nothing": before a coordinator is seen, commands wait (a few, briefly) for its
//! status, then are refused as `no_coordinator`. An epoch (UNIX ms at the coordinator's
//! start) further ahead of this host's clock than a tolerance is `from_future`, so that no
//! single message can claim an epoch that would lock the real coordinator out.
//!
//! Pure: the agent's loop feeds it liveliness, statuses and the wall clock.

use dyad_proto::{RejectReason, Rejection};

/// What to do with a command's epoch now.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Admission {
    /// The epoch of the live coordinator.
    Admit,
    /// No coordinator seen yet (alive and with a status): hold it until one is, or until
    /// it is too old.
    Wait,
}

/// The coordinator as an agent sees it.
#[derive(Clone, Debug, PartialEq)]
pub struct CoordinatorWatch {
    alive: bool,
    epoch: Option<u64>,
    /// How far an epoch may be ahead of the wall clock (ms).
    future_tolerance_ms: u64,
}

impl CoordinatorWatch {
    /// `future_tolerance` in s (wall clocks of two hosts, NTP-synchronised, agree far
    /// better than this).
    pub fn new(future_tolerance: f64) -> CoordinatorWatch {
        CoordinatorWatch {
            alive: false,
            epoch: None,
            future_tolerance_ms: (future_tolerance * 1e3).max(0.0) as u64,
        }
    }

    /// The coordinator's liveliness token appeared (true) or vanished (false). Gone, its
    /// epoch is forgotten: a restarted coordinator must announce its new one.
    pub fn on_liveliness(&mut self, alive: bool) {
        self.alive = alive;
        if !alive {
            self.epoch = None;
        }
    }

    /// A team status from the coordinator (the key is its alone under the access policy)
    /// at wall time `now_ms` (UNIX ms). An epoch from the future is not believed.
    pub fn on_status(&mut self, epoch: u64, now_ms: u64) -> Result<(), Rejection> {
        self.check_future(epoch, now_ms)?;
        self.epoch = Some(epoch);
        Ok(())
    }

    /// The epoch of the coordinator seen alive, if any.
    pub fn epoch(&self) -> Option<u64> {
        self.epoch.filter(|_| self.alive)
    }

    fn check_future(&self, epoch: u64, now_ms: u64) -> Result<(), Rejection> {
        if epoch > now_ms.saturating_add(self.future_tolerance_ms) {
            return Err(Rejection::new(
                RejectReason::FromFuture,
                format!(
                    "epoch {epoch} is {:.3} s ahead of this host's clock (at most {:.3} s)",
                    (epoch - now_ms) as f64 * 1e-3,
                    self.future_tolerance_ms as f64 * 1e-3
                ),
            ));
        }
        Ok(())
    }

    /// Whether a command of `epoch` may be applied, at wall time `now_ms`.
    pub fn admit(&self, epoch: u64, now_ms: u64) -> Result<Admission, Rejection> {
        self.check_future(epoch, now_ms)?;
        match self.epoch() {
            Some(e) if e == epoch => Ok(Admission::Admit),
            Some(e) => Err(Rejection::new(
                RejectReason::NoCoordinator,
                format!("epoch {epoch} is not that of the live coordinator ({e})"),
            )),
            None => Ok(Admission::Wait),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const NOW: u64 = 1_800_000_000_000;

    #[test]
    fn nothing_is_admitted_before_a_coordinator_is_seen() {
        let mut w = CoordinatorWatch::new(5.0);
        assert_eq!(w.admit(1, NOW), Ok(Admission::Wait));
        w.on_liveliness(true);
        assert_eq!(
            w.admit(NOW - 10, NOW),
            Ok(Admission::Wait),
            "alive, no status yet"
        );
        w.on_status(NOW - 10, NOW).unwrap();
        assert_eq!(w.admit(NOW - 10, NOW), Ok(Admission::Admit));
        // Any other epoch — an old one, epoch 1, a forged one — is refused.
        for e in [1, NOW - 11, NOW - 9] {
            assert_eq!(
                w.admit(e, NOW).unwrap_err().reason,
                RejectReason::NoCoordinator
            );
        }
    }

    #[test]
    fn a_future_epoch_is_refused_and_cannot_become_the_coordinators() {
        let mut w = CoordinatorWatch::new(5.0);
        w.on_liveliness(true);
        let far = NOW + 3_600_000;
        assert_eq!(
            w.on_status(far, NOW).unwrap_err().reason,
            RejectReason::FromFuture
        );
        assert_eq!(
            w.admit(far, NOW).unwrap_err().reason,
            RejectReason::FromFuture
        );
        w.on_status(NOW, NOW).unwrap();
        assert_eq!(
            w.admit(far, NOW).unwrap_err().reason,
            RejectReason::FromFuture
        );
        // The genuine coordinator is not locked out.
        assert_eq!(w.admit(NOW, NOW + 1), Ok(Admission::Admit));
        // Within the tolerance (clocks of two hosts) is fine.
        assert!(w.on_status(NOW + 4_000, NOW).is_ok());
    }

    #[test]
    fn a_lost_coordinator_takes_its_epoch_with_it() {
        let mut w = CoordinatorWatch::new(5.0);
        w.on_liveliness(true);
        w.on_status(NOW, NOW).unwrap();
        w.on_liveliness(false);
        assert_eq!(w.epoch(), None);
        w.on_liveliness(true);
        assert_eq!(
            w.admit(NOW, NOW),
            Ok(Admission::Wait),
            "a restart announces anew"
        );
        w.on_status(NOW + 500, NOW + 500).unwrap();
        assert_eq!(w.admit(NOW + 500, NOW + 600), Ok(Admission::Admit));
        assert_eq!(
            w.admit(NOW, NOW + 600).unwrap_err().reason,
            RejectReason::NoCoordinator
        );
    }
}
