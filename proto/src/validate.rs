//! Why a message is refused, and the checks that decide it.
//!
//! Every message that arrives from the network goes through [`crate::decode`]: it is
//! parsed, then [`Validate::validate`]d. A refused message gets one [`RejectReason`]
//! (stable snake-case names for counters and logs) and a human-readable detail naming
//! the field. Nothing refused is ever applied.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};

use nalgebra::DMatrix;

use crate::keys::check_id;

pub use crate::reject::{MAX_DETAIL, RejectReason, Rejection};

/// Checks everything a receiver can check from the message alone. Freshness, target and
/// command order need the receiver's state: see [`check_fresh`], [`check_target`],
/// [`CommandGate`].
///
/// Two passes, so that the cost of refusing a message is bounded by its cheapest fault:
/// [`Validate::validate_cheap`] runs every check whose cost is a small constant per number
/// or character of the message, and only when all of them passed does
/// [`Validate::validate_costly`] run the iterative linear algebra (eigenvalues). A message
/// that is wrong in a cheap way is refused with the cheap reason without paying for a
/// decomposition. Each pass of a message calls the same pass of its parts.
pub trait Validate {
    /// Header, finiteness and |x| ≤ [`MAX_MAGNITUDE`], dimensions and counts, ids, text,
    /// bounds, symmetry, rotations (fixed 3×3 arithmetic, no iteration), and the cheap
    /// half (finite entries, symmetry) of every positivity check.
    fn validate_cheap(&self) -> Result<(), Rejection>;

    /// The costly half of the positivity checks: eigenvalues (positive definite,
    /// semidefinite, positive real parts). Run only after [`Validate::validate_cheap`]
    /// passed, so it may rely on finite entries and on symmetry where that is required.
    /// Nothing by default.
    fn validate_costly(&self) -> Result<(), Rejection> {
        Ok(())
    }

    /// Both passes, cheap first.
    fn validate(&self) -> Result<(), Rejection> {
        self.validate_cheap()?;
        self.validate_costly()
    }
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
        self.record_n(reason, 1);
    }

    pub fn record_n(&self, reason: RejectReason, n: u64) {
        self.counts[reason.index()].fetch_add(n, Ordering::Relaxed);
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

    /// [`RejectCounters::snapshot`] as it goes on the wire (`rejected` of a status).
    pub fn tally(&self) -> RejectTally {
        self.snapshot()
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect()
    }

    /// Adds every count of `other` to these.
    pub fn absorb(&self, other: &RejectCounters) {
        for r in RejectReason::ALL {
            self.counts[r.index()].fetch_add(other.get(r), Ordering::Relaxed);
        }
    }
}

/// Refusals counted by reason name (`rejected` in `TeamStatus` and `PartnerState`): what
/// a service refused since it started, so that a flood or a forger shows in its status.
pub type RejectTally = BTreeMap<String, u64>;

/// A tally names known reasons only (so its size is bounded too).
pub(crate) fn tally(what: &str, t: &RejectTally) -> Result<(), Rejection> {
    for name in t.keys() {
        if !RejectReason::ALL.iter().any(|r| r.as_str() == name) {
            return Err(Rejection::new(
                RejectReason::Malformed,
                format!("{what}: {name:?} is not a rejection reason"),
            ));
        }
    }
    Ok(())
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

/// Every floating-point number inside free-form JSON (an event's `data`) within
/// ±[`MAX_MAGNITUDE`], like the numbers of typed fields. Integers (JSON numbers without a
/// fraction or exponent that fit 64 bits: epochs, command ids, counts) are exempt, as
/// typed integer fields are. JSON itself cannot carry NaN or ±∞. Iterative (an explicit
/// stack), linear in the size of the value.
pub(crate) fn json_numbers(what: &str, v: &serde_json::Value) -> Result<(), Rejection> {
    use serde_json::Value;
    let mut stack = vec![v];
    while let Some(v) = stack.pop() {
        match v {
            Value::Number(n) if n.is_f64() => {
                let x = n.as_f64().unwrap_or(f64::NAN);
                if !within_magnitude(x) {
                    return finite(&format!("a number in {what}"), x);
                }
            }
            Value::Array(a) => stack.extend(a),
            Value::Object(m) => stack.extend(m.values()),
            _ => {}
        }
    }
    Ok(())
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

/// Finite and symmetric within [`SYMMETRY_TOLERANCE`]. Cheap: N² comparisons, no
/// allocation.
pub(crate) fn symmetric<const N: usize>(what: &str, m: &[[f64; N]; N]) -> Result<(), Rejection> {
    finite_matrix(what, m)?;
    let mut scale = 1.0_f64;
    let mut asym = 0.0_f64;
    for (i, row) in m.iter().enumerate() {
        for (j, x) in row.iter().enumerate() {
            scale = scale.max(x.abs());
            if j > i {
                asym = asym.max((x - m[j][i]).abs());
            }
        }
    }
    if asym > SYMMETRY_TOLERANCE * scale {
        return Err(Rejection::new(
            RejectReason::NotSymmetric,
            format!("{what}: ‖A − Aᵀ‖_max = {asym:e} (scale {scale:e})"),
        ));
    }
    Ok(())
}

/// Which pass of [`Validate`] a check is asked for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Pass {
    /// [`Validate::validate_cheap`].
    Cheap,
    /// [`Validate::validate_costly`].
    Costly,
}

/// What a matrix must be, beyond finite. Each rule has a cheap half (finite entries within
/// ±[`MAX_MAGNITUDE`], and symmetry when the rule asks for it) and a costly half (the
/// eigenvalues), run in the two passes of [`Validate`]: a message lists its matrices once,
/// in a function taking the [`Pass`], and each pass calls it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Positivity {
    /// Symmetric positive definite (mass matrices).
    Definite,
    /// Symmetric positive semidefinite within [`PSD_TOLERANCE`] (springs: human stiffness).
    Semidefinite,
    /// Every eigenvalue with a positive real part, symmetry not required (gains, a robot's
    /// stiffness).
    PositiveReal,
    /// Every eigenvalue with a non-negative real part within [`PSD_TOLERANCE`] (damping).
    NonNegativeReal,
}

impl Positivity {
    /// The half of the check that belongs to `pass`.
    pub(crate) fn check<const N: usize>(
        self,
        pass: Pass,
        what: &str,
        m: &[[f64; N]; N],
    ) -> Result<(), Rejection> {
        match pass {
            Pass::Cheap => self.cheap(what, m),
            Pass::Costly => self.costly(what, m),
        }
    }

    /// Finite entries, and symmetry for [`Positivity::Definite`] and
    /// [`Positivity::Semidefinite`].
    pub(crate) fn cheap<const N: usize>(
        self,
        what: &str,
        m: &[[f64; N]; N],
    ) -> Result<(), Rejection> {
        match self {
            Positivity::Definite | Positivity::Semidefinite => symmetric(what, m),
            Positivity::PositiveReal | Positivity::NonNegativeReal => finite_matrix(what, m),
        }
    }

    /// The eigenvalues. Expects the cheap half to have passed; still refuses a non-finite
    /// matrix (36 comparisons) rather than iterate on it.
    pub(crate) fn costly<const N: usize>(
        self,
        what: &str,
        m: &[[f64; N]; N],
    ) -> Result<(), Rejection> {
        finite_matrix(what, m)?;
        match self {
            Positivity::Definite => spd_eigen(what, m),
            Positivity::Semidefinite => psd_eigen(what, m),
            Positivity::PositiveReal => eigen_real_part(what, m, true),
            Positivity::NonNegativeReal => eigen_real_part(what, m, false),
        }
    }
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

/// Positive definite (the costly half of [`Positivity::Definite`]): every eigenvalue of
/// the symmetric part above numerical zero (N·ε·λ_max), for mass matrices. Near a
/// singularity Λ grows large along the lost direction; it does not lose positivity, so a
/// huge condition number still passes.
fn spd_eigen<const N: usize>(what: &str, m: &[[f64; N]; N]) -> Result<(), Rejection> {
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

/// Positive semidefinite within [`PSD_TOLERANCE`] (the costly half of
/// [`Positivity::Semidefinite`]).
fn psd_eigen<const N: usize>(what: &str, m: &[[f64; N]; N]) -> Result<(), Rejection> {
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
/// [`PSD_TOLERANCE`] (the costly half of [`Positivity::PositiveReal`] and
/// [`Positivity::NonNegativeReal`]). Gains after compensation, and Λ K_Px, are full
/// non-symmetric matrices, so symmetry is not asked for; what matters is that the closed
/// loop restores every direction (K_Px) and that the static map f → δ is invertible
/// (stiffness).
fn eigen_real_part<const N: usize>(
    what: &str,
    m: &[[f64; N]; N],
    strict: bool,
) -> Result<(), Rejection> {
    let a = dmatrix(m);
    let scale = max_abs(&a);
    let min = min_real_part(&a).ok_or_else(|| {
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

/// The smallest real part of `a`'s eigenvalues by a bounded Schur iteration (nalgebra's
/// `complex_eigenvalues` alone may never end); `None` when it does not converge. Its
/// tolerance scales with `a` (an absolute ε never converges for gains of 1e3–1e4), looser
/// twice if it stalls — the same iteration as `dyad_deviation::min_eigenvalue_real_part`.
fn min_real_part(a: &DMatrix<f64>) -> Option<f64> {
    let scale = a.norm().max(1.0);
    let schur = [1.0, 1e3, 1e6]
        .into_iter()
        .find_map(|k| nalgebra::Schur::try_new(a.clone(), k * f64::EPSILON * scale, 10_000))?;
    let re = schur.complex_eigenvalues();
    Some(re.iter().map(|l| l.re).fold(f64::INFINITY, f64::min))
}

/// Orthonormal with determinant +1, within [`ROTATION_TOLERANCE`]. Cheap: fixed 3×3
/// arithmetic (RᵀR and the determinant), no iteration.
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
mod tests;
