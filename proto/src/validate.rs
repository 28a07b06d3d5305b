//! Why a message is refused, and the checks that decide it.
//!
//! Every message that arrives from the network goes through [`crate::decode`]: it is
//! parsed, then [`Validate::validate`]d. A refused message gets one [`RejectReason`]
//! (stable snake-case names for counters and logs) and a human-readable detail naming
//! the field. Nothing refused is ever applied.

use std::collections::BTreeMap;
use std::fmt;
use std::sync::atomic::{AtomicU64, Ordering};

use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

use crate::keys::check_id;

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
}

impl RejectReason {
    /// Every reason, in a fixed order (the index of counters).
    pub const ALL: [RejectReason; 16] = [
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
        }
    }

    fn index(self) -> usize {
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

impl Rejection {
    pub fn new(reason: RejectReason, detail: impl Into<String>) -> Rejection {
        Rejection {
            reason,
            detail: detail.into(),
        }
    }

    /// Prefixes the detail with where the problem was found (e.g. a field path).
    pub fn context(mut self, what: impl fmt::Display) -> Rejection {
        self.detail = format!("{what}: {}", self.detail);
        self
    }
}

/// Checks everything a receiver can check from the message alone. Freshness, target and
/// command order need the receiver's state: see [`check_fresh`], [`check_target`],
/// [`CommandGate`].
pub trait Validate {
    fn validate(&self) -> Result<(), Rejection>;
}

/// Largest magnitude accepted in any number (|x| ≤ 1e12). Beyond it products of two
/// entries approach overflow in the receivers' linear algebra; no dyad quantity in SI
/// units gets near it (UNIX time is ~1.8e9 s).
pub const MAX_MAGNITUDE: f64 = 1e12;

/// Longest accepted free text (controller names, reasons, messages), in bytes.
pub const MAX_TEXT: usize = 1024;

/// Largest joint count in joint states and torque commands.
pub const MAX_JOINTS: usize = 32;

/// Largest number of partners, alarms, planned ramps, … in one message.
pub const MAX_ITEMS: usize = 64;

/// Relative tolerance for symmetry: ‖A − Aᵀ‖_max ≤ tol · max(‖A‖_max, 1). Loose enough
/// for products like R Λ Rᵀ computed in floating point or printed with 9 digits.
pub const SYMMETRY_TOLERANCE: f64 = 1e-8;

/// Relative tolerance for semidefiniteness: λ_min ≥ −tol · max|λ|.
pub const PSD_TOLERANCE: f64 = 1e-9;

/// Tolerance on ‖RᵀR − I‖_max and |det R − 1| of rotation matrices (six printed digits pass).
pub const ROTATION_TOLERANCE: f64 = 1e-5;

/// How far in the future a stamp may be before [`check_fresh`] refuses it (s): clock
/// skew between loopback processes or NTP-synchronised machines stays well below.
pub const FUTURE_TOLERANCE_S: f64 = 0.1;

/// Stamp check: `Stale` if `stamp` is older than `max_age` before `now`, `FromFuture`
/// if it is more than [`FUTURE_TOLERANCE_S`] ahead. All in seconds, same clock.
pub fn check_fresh(stamp: f64, now: f64, max_age: f64) -> Result<(), Rejection> {
    check_fresh_with(stamp, now, max_age, FUTURE_TOLERANCE_S)
}

/// [`check_fresh`] with an explicit future tolerance (s).
pub fn check_fresh_with(
    stamp: f64,
    now: f64,
    max_age: f64,
    future_tolerance: f64,
) -> Result<(), Rejection> {
    if !stamp.is_finite() || !now.is_finite() {
        return Err(Rejection::new(
            RejectReason::NonFinite,
            format!("stamp {stamp} or clock {now} is not finite"),
        ));
    }
    let age = now - stamp;
    if age > max_age {
        return Err(Rejection::new(
            RejectReason::Stale,
            format!("stamp {stamp:.6} s is {age:.6} s old (at most {max_age} s)"),
        ));
    }
    if -age > future_tolerance {
        return Err(Rejection::new(
            RejectReason::FromFuture,
            format!(
                "stamp {stamp:.6} s is {:.6} s ahead of the clock (at most {future_tolerance} s)",
                -age
            ),
        ));
    }
    Ok(())
}

/// `WrongTarget` unless `got` (the id a message is addressed to) is `me`.
pub fn check_target(me: &str, got: &str) -> Result<(), Rejection> {
    if me == got {
        Ok(())
    } else {
        Err(Rejection::new(
            RejectReason::WrongTarget,
            format!("addressed to {got:?}, this is {me:?}"),
        ))
    }
}

/// `WrongSender` unless `got` (the sender or id in a payload) matches the id in the key.
pub fn check_sender(key_id: &str, got: &str) -> Result<(), Rejection> {
    if key_id == got {
        Ok(())
    } else {
        Err(Rejection::new(
            RejectReason::WrongSender,
            format!("payload names {got:?} but came on the key of {key_id:?}"),
        ))
    }
}

/// Orders gain commands by (epoch, command id): a restarted coordinator picks a larger
/// epoch, so its commands supersede the old one's even though its ids start again.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct CommandGate {
    last: Option<(u64, u64)>,
}

impl CommandGate {
    pub fn new() -> CommandGate {
        CommandGate::default()
    }

    /// The (epoch, command id) last admitted.
    pub fn last(&self) -> Option<(u64, u64)> {
        self.last
    }

    /// Admits (epoch, id) if it is newer than everything admitted so far (`OldCommand`
    /// otherwise: a late duplicate, a replay, or a stale coordinator).
    pub fn admit(&mut self, epoch: u64, command_id: u64) -> Result<(), Rejection> {
        if let Some((le, li)) = self.last
            && (epoch, command_id) <= (le, li)
        {
            return Err(Rejection::new(
                RejectReason::OldCommand,
                format!(
                    "command (epoch {epoch}, id {command_id}) is not newer than (epoch {le}, id {li})"
                ),
            ));
        }
        self.last = Some((epoch, command_id));
        Ok(())
    }
}

/// Rejections counted per reason. Lock-free, so a zenoh callback thread and a status
/// reporter can share one through an `Arc`.
#[derive(Debug, Default)]
pub struct RejectCounters {
    counts: [AtomicU64; RejectReason::ALL.len()],
}

impl RejectCounters {
    pub fn new() -> RejectCounters {
        RejectCounters::default()
    }

    pub fn record(&self, reason: RejectReason) {
        self.counts[reason.index()].fetch_add(1, Ordering::Relaxed);
    }

    pub fn get(&self, reason: RejectReason) -> u64 {
        self.counts[reason.index()].load(Ordering::Relaxed)
    }

    pub fn total(&self) -> u64 {
        self.counts.iter().map(|c| c.load(Ordering::Relaxed)).sum()
    }

    /// Non-zero counts by stable name, for status reports.
    pub fn snapshot(&self) -> BTreeMap<&'static str, u64> {
        RejectReason::ALL
            .iter()
            .map(|r| (r.as_str(), self.get(*r)))
            .filter(|(_, n)| *n > 0)
            .collect()
    }
}

// ---- checks used by the Validate impls ----

pub(crate) fn finite(what: &str, x: f64) -> Result<(), Rejection> {
    if !x.is_finite() {
        return Err(Rejection::new(
            RejectReason::NonFinite,
            format!("{what} is {x}"),
        ));
    }
    if x.abs() > MAX_MAGNITUDE {
        return Err(Rejection::new(
            RejectReason::OutOfBounds,
            format!("{what} = {x:e} exceeds ±{MAX_MAGNITUDE:e}"),
        ));
    }
    Ok(())
}

/// Finite and within ±[`MAX_MAGNITUDE`]: what [`finite`] accepts.
fn within_magnitude(x: f64) -> bool {
    x.is_finite() && x.abs() <= MAX_MAGNITUDE
}

// The element's name is formatted only for a refusal: these run on every message of the
// control loop, where formatting a name per number cost more than the rest of the check.
pub(crate) fn finite_slice(what: &str, xs: &[f64]) -> Result<(), Rejection> {
    match xs.iter().position(|x| !within_magnitude(*x)) {
        Some(i) => finite(&format!("{what}[{i}]"), xs[i]),
        None => Ok(()),
    }
}

pub(crate) fn finite_matrix<const N: usize>(
    what: &str,
    m: &[[f64; N]; N],
) -> Result<(), Rejection> {
    for (i, row) in m.iter().enumerate() {
        if let Some(j) = row.iter().position(|x| !within_magnitude(*x)) {
            return finite(&format!("{what}[{i}][{j}]"), row[j]);
        }
    }
    Ok(())
}

pub(crate) fn non_negative(what: &str, x: f64) -> Result<(), Rejection> {
    finite(what, x)?;
    if x < 0.0 {
        return Err(Rejection::new(
            RejectReason::OutOfBounds,
            format!("{what} = {x} is negative"),
        ));
    }
    Ok(())
}

pub(crate) fn id(what: &str, s: &str) -> Result<(), Rejection> {
    check_id(s).map_err(|r| r.context(what))
}

pub(crate) fn text(what: &str, s: &str) -> Result<(), Rejection> {
    if s.len() > MAX_TEXT {
        return Err(Rejection::new(
            RejectReason::OutOfBounds,
            format!("{what} is {} bytes long (at most {MAX_TEXT})", s.len()),
        ));
    }
    if let Some(c) = s
        .chars()
        .find(|c| c.is_control() && *c != '\n' && *c != '\t')
    {
        return Err(Rejection::new(
            RejectReason::OutOfBounds,
            format!("{what} contains control character {c:?}"),
        ));
    }
    Ok(())
}

pub(crate) fn count(what: &str, n: usize, max: usize) -> Result<(), Rejection> {
    if n > max {
        return Err(Rejection::new(
            RejectReason::Dimension,
            format!("{what} has {n} elements (at most {max})"),
        ));
    }
    Ok(())
}

fn dmatrix<const N: usize>(m: &[[f64; N]; N]) -> DMatrix<f64> {
    DMatrix::from_fn(N, N, |i, j| m[i][j])
}

fn max_abs(m: &DMatrix<f64>) -> f64 {
    m.iter().fold(0.0_f64, |a, x| a.max(x.abs()))
}

/// Finite and symmetric within [`SYMMETRY_TOLERANCE`].
pub(crate) fn symmetric<const N: usize>(what: &str, m: &[[f64; N]; N]) -> Result<(), Rejection> {
    finite_matrix(what, m)?;
    let a = dmatrix(m);
    let scale = max_abs(&a).max(1.0);
    let asym = max_abs(&(&a - a.transpose()));
    if asym > SYMMETRY_TOLERANCE * scale {
        return Err(Rejection::new(
            RejectReason::NotSymmetric,
            format!("{what}: ‖A − Aᵀ‖_max = {asym:e} (scale {scale:e})"),
        ));
    }
    Ok(())
}

fn symmetric_eigenvalues<const N: usize>(
    what: &str,
    m: &[[f64; N]; N],
) -> Result<Vec<f64>, Rejection> {
    let a = dmatrix(m);
    let a = (&a + a.transpose()) * 0.5;
    nalgebra::SymmetricEigen::try_new(a, f64::EPSILON, 10_000)
        .map(|e| e.eigenvalues.iter().copied().collect())
        .ok_or_else(|| {
            Rejection::new(
                RejectReason::NotPositive,
                format!("{what}: eigenvalues did not converge"),
            )
        })
}

/// Symmetric positive definite: symmetric and every eigenvalue above numerical zero
/// (N·ε·λ_max), for mass matrices. Near a singularity Λ grows large along the lost
/// direction; it does not lose positivity, so a huge condition number still passes.
pub(crate) fn spd<const N: usize>(what: &str, m: &[[f64; N]; N]) -> Result<(), Rejection> {
    symmetric(what, m)?;
    let eig = symmetric_eigenvalues(what, m)?;
    let min = eig.iter().copied().fold(f64::INFINITY, f64::min);
    let max = eig.iter().copied().fold(0.0_f64, f64::max);
    if min <= N as f64 * f64::EPSILON * max {
        return Err(Rejection::new(
            RejectReason::NotPositive,
            format!("{what}: smallest eigenvalue {min:e} is not positive"),
        ));
    }
    Ok(())
}

/// Symmetric positive semidefinite within [`PSD_TOLERANCE`] (springs: human stiffness).
pub(crate) fn sym_psd<const N: usize>(what: &str, m: &[[f64; N]; N]) -> Result<(), Rejection> {
    symmetric(what, m)?;
    let eig = symmetric_eigenvalues(what, m)?;
    let min = eig.iter().copied().fold(f64::INFINITY, f64::min);
    let scale = eig.iter().fold(0.0_f64, |a, x| a.max(x.abs()));
    if min < -PSD_TOLERANCE * scale {
        return Err(Rejection::new(
            RejectReason::NotPositive,
            format!("{what}: smallest eigenvalue {min:e} is negative"),
        ));
    }
    Ok(())
}

/// Every eigenvalue has a positive real part (`strict`) or a non-negative one within
/// [`PSD_TOLERANCE`]. Gains after compensation, and Λ K_Px, are full non-symmetric
/// matrices, so symmetry is not asked for; what matters is that the closed loop restores
/// every direction (K_Px) and that the static map f → δ is invertible (stiffness).
pub(crate) fn positive_eigen_real<const N: usize>(
    what: &str,
    m: &[[f64; N]; N],
    strict: bool,
) -> Result<(), Rejection> {
    finite_matrix(what, m)?;
    let a = dmatrix(m);
    let scale = max_abs(&a);
    // The bounded Schur iteration of the deviation layer (its tolerance scales with the
    // matrix: an absolute ε never converges for gains of 1e3–1e4).
    let min = dyad_deviation::min_eigenvalue_real_part(&a).ok_or_else(|| {
        Rejection::new(
            RejectReason::NotPositive,
            format!("{what}: eigenvalues did not converge"),
        )
    })?;
    let ok = if strict {
        min > 0.0
    } else {
        min >= -PSD_TOLERANCE * scale
    };
    if !ok {
        return Err(Rejection::new(
            RejectReason::NotPositive,
            format!(
                "{what}: an eigenvalue has real part {min:e} ({})",
                if strict {
                    "must be > 0"
                } else {
                    "must be ≥ 0"
                }
            ),
        ));
    }
    Ok(())
}

/// Orthonormal with determinant +1, within [`ROTATION_TOLERANCE`].
pub(crate) fn rotation(what: &str, m: &[[f64; 3]; 3]) -> Result<(), Rejection> {
    finite_matrix(what, m)?;
    let r = nalgebra::Matrix3::from_fn(|i, j| m[i][j]);
    let err = (r.transpose() * r - nalgebra::Matrix3::identity())
        .iter()
        .fold(0.0_f64, |a, x| a.max(x.abs()));
    let det = r.determinant();
    if err > ROTATION_TOLERANCE || (det - 1.0).abs() > ROTATION_TOLERANCE {
        return Err(Rejection::new(
            RejectReason::NotRotation,
            format!("{what}: ‖RᵀR − I‖_max = {err:e}, det R = {det}"),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_stable_and_match_serde() {
        for r in RejectReason::ALL {
            let json = serde_json::to_string(&r).unwrap();
            assert_eq!(json, format!("\"{}\"", r.as_str()));
            assert_eq!(RejectReason::ALL[r.index()], r);
        }
    }

    #[test]
    fn freshness() {
        assert!(check_fresh(10.0, 10.5, 1.0).is_ok());
        assert!(check_fresh(10.05, 10.0, 1.0).is_ok());
        assert_eq!(
            check_fresh(8.0, 10.0, 1.0).unwrap_err().reason,
            RejectReason::Stale
        );
        assert_eq!(
            check_fresh(11.0, 10.0, 1.0).unwrap_err().reason,
            RejectReason::FromFuture
        );
        assert_eq!(
            check_fresh(f64::NAN, 10.0, 1.0).unwrap_err().reason,
            RejectReason::NonFinite
        );
    }

    #[test]
    fn command_gate_orders_by_epoch_then_id() {
        let mut g = CommandGate::new();
        assert!(g.admit(5, 1).is_ok());
        assert!(g.admit(5, 2).is_ok());
        assert_eq!(g.admit(5, 2).unwrap_err().reason, RejectReason::OldCommand);
        assert_eq!(g.admit(4, 99).unwrap_err().reason, RejectReason::OldCommand);
        assert!(
            g.admit(6, 0).is_ok(),
            "a new coordinator epoch restarts ids"
        );
        assert_eq!(g.last(), Some((6, 0)));
    }

    #[test]
    fn target_and_sender() {
        assert!(check_target("left", "left").is_ok());
        assert_eq!(
            check_target("left", "right").unwrap_err().reason,
            RejectReason::WrongTarget
        );
        assert_eq!(
            check_sender("left", "right").unwrap_err().reason,
            RejectReason::WrongSender
        );
    }

    #[test]
    fn counters() {
        let c = RejectCounters::new();
        c.record(RejectReason::Malformed);
        c.record(RejectReason::Malformed);
        c.record(RejectReason::Stale);
        assert_eq!(c.get(RejectReason::Malformed), 2);
        assert_eq!(c.total(), 3);
        let snap = c.snapshot();
        assert_eq!(snap.get("malformed"), Some(&2));
        assert_eq!(snap.get("stale"), Some(&1));
        assert_eq!(snap.len(), 2);
    }

    #[test]
    fn matrix_checks() {
        let mut a = [[0.0; 3]; 3];
        for (i, row) in a.iter_mut().enumerate() {
            row[i] = 2.0;
        }
        assert!(spd("a", &a).is_ok());
        assert!(sym_psd("a", &a).is_ok());
        a[0][1] = 5.0;
        assert_eq!(
            symmetric("a", &a).unwrap_err().reason,
            RejectReason::NotSymmetric
        );
        // Non-symmetric but every eigenvalue positive: a valid gain.
        assert!(positive_eigen_real("a", &a, true).is_ok());
        a[1][0] = 5.0; // symmetric, eigenvalues 7, -3, 2
        assert_eq!(spd("a", &a).unwrap_err().reason, RejectReason::NotPositive);
        assert_eq!(
            positive_eigen_real("a", &a, true).unwrap_err().reason,
            RejectReason::NotPositive
        );
        // Rotation about z by 90°, then a reflection.
        let r = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]];
        assert!(rotation("r", &r).is_ok());
        let f = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]];
        assert_eq!(
            rotation("r", &f).unwrap_err().reason,
            RejectReason::NotRotation
        );
        assert_eq!(
            finite("x", 1e300).unwrap_err().reason,
            RejectReason::OutOfBounds
        );
        assert_eq!(
            finite("x", f64::INFINITY).unwrap_err().reason,
            RejectReason::NonFinite
        );
    }
}
