//! Why a message is refused: the stable [`RejectReason`] and the [`Rejection`] that carries
//! it with a bounded detail. Below both the key grammar ([`crate::keys`]) and the
//! message checks ([`crate::validate`]), which refuse with it.

use std::fmt;

use serde::{Deserialize, Serialize};

/// Why a message was refused. The snake-case names ([`RejectReason::as_str`]) are stable:
/// counters, logs and other languages' clients key on them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RejectReason {
    /// Not JSON, or not the expected message shape (missing, extra or mistyped fields).
    Malformed,
    /// `header.schema` is not [`crate::SCHEMA_VERSION`].
    Schema,
    /// A number is NaN or ±∞ (in JSON: a literal that overflows f64, like `1e999`).
    NonFinite,
    /// A vector or matrix of the wrong size, or too many elements.
    Dimension,
    /// A matrix that must be positive (definite or semidefinite) is not.
    NotPositive,
    /// A matrix that must be symmetric is not.
    NotSymmetric,
    /// A rotation matrix that is not orthonormal with determinant +1.
    NotRotation,
    /// A number or text outside its allowed range (negative duration, kp_min > kp_max, …).
    OutOfBounds,
    /// An id, team or world name of bad syntax.
    BadId,
    /// Older than the receiver accepts.
    Stale,
    /// Stamped later than the receiver's clock by more than the tolerance.
    FromFuture,
    /// A key or message of another team.
    WrongTeam,
    /// A gain command addressed to another partner, or a joint state for another arm.
    WrongTarget,
    /// The sender or id in the payload disagrees with the key it came on.
    WrongSender,
    /// A gain command older than one already applied (epoch, command id).
    OldCommand,
    /// A payload larger than [`crate::MAX_PAYLOAD_BYTES`].
    TooLarge,
    /// A gain command from an epoch that is not the one of the coordinator the agent sees
    /// alive (its liveliness token and its team status): no command without a coordinator.
    NoCoordinator,
    /// Dropped unread: its key was over its sender's message budget (a flood).
    Flooding,
    /// Dropped unread: a newer message on the same latest-wins key had arrived.
    Superseded,
    /// A gain command to an agent in its safe hold (it missed its control deadlines): it
    /// applies none until restarted.
    SafeHold,
    /// A gain command whose grasp stiffness Λ K_Px is not symmetric (within the agent's
    /// stated tolerance): not a spring, a circulatory force field (docs/decisions.md
    /// §Real springs).
    NotASpring,
}

impl RejectReason {
    /// Every reason, in a fixed order (the index of counters).
    pub const ALL: [RejectReason; 21] = [
        RejectReason::Malformed,
        RejectReason::Schema,
        RejectReason::NonFinite,
        RejectReason::Dimension,
        RejectReason::NotPositive,
        RejectReason::NotSymmetric,
        RejectReason::NotRotation,
        RejectReason::OutOfBounds,
        RejectReason::BadId,
        RejectReason::Stale,
        RejectReason::FromFuture,
        RejectReason::WrongTeam,
        RejectReason::WrongTarget,
        RejectReason::WrongSender,
        RejectReason::OldCommand,
        RejectReason::TooLarge,
        RejectReason::NoCoordinator,
        RejectReason::Flooding,
        RejectReason::Superseded,
        RejectReason::SafeHold,
        RejectReason::NotASpring,
    ];

    /// Stable snake-case name, identical to the serde representation.
    pub fn as_str(self) -> &'static str {
        match self {
            RejectReason::Malformed => "malformed",
            RejectReason::Schema => "schema",
            RejectReason::NonFinite => "non_finite",
            RejectReason::Dimension => "dimension",
            RejectReason::NotPositive => "not_positive",
            RejectReason::NotSymmetric => "not_symmetric",
            RejectReason::NotRotation => "not_rotation",
            RejectReason::OutOfBounds => "out_of_bounds",
            RejectReason::BadId => "bad_id",
            RejectReason::Stale => "stale",
            RejectReason::FromFuture => "from_future",
            RejectReason::WrongTeam => "wrong_team",
            RejectReason::WrongTarget => "wrong_target",
            RejectReason::WrongSender => "wrong_sender",
            RejectReason::OldCommand => "old_command",
            RejectReason::TooLarge => "too_large",
            RejectReason::NoCoordinator => "no_coordinator",
            RejectReason::Flooding => "flooding",
            RejectReason::Superseded => "superseded",
            RejectReason::SafeHold => "safe_hold",
            RejectReason::NotASpring => "not_a_spring",
        }
    }

    pub(crate) fn index(self) -> usize {
        self as usize
    }
}

impl fmt::Display for RejectReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A refused message: the reason (for counters) and what exactly was wrong (for logs).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize, thiserror::Error)]
#[error("{reason}: {detail}")]
pub struct Rejection {
    pub reason: RejectReason,
    pub detail: String,
}

/// Longest [`Rejection::detail`] (bytes; longer ones are cut, ending in `…`). A detail
/// may quote what it refuses — serde quotes a mistyped string whole — and a refusal must
/// not carry a payload's worth of text into every log line and `rejected` event.
pub const MAX_DETAIL: usize = 512;

fn bounded_detail(mut s: String) -> String {
    if s.len() > MAX_DETAIL {
        let mut end = MAX_DETAIL - '…'.len_utf8();
        while !s.is_char_boundary(end) {
            end -= 1;
        }
        s.truncate(end);
        s.push('…');
    }
    s
}

impl Rejection {
    /// A refusal; `detail` is cut to [`MAX_DETAIL`] bytes.
    pub fn new(reason: RejectReason, detail: impl Into<String>) -> Rejection {
        Rejection {
            reason,
            detail: bounded_detail(detail.into()),
        }
    }

    /// Prefixes the detail with where the problem was found (e.g. a field path).
    pub fn context(mut self, what: impl fmt::Display) -> Rejection {
        self.detail = bounded_detail(format!("{what}: {}", self.detail));
        self
    }
}
