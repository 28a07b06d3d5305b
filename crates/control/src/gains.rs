//! Gain matrices and their ramps.
//!
//! Gains an agent applies change by ramps only (docs/conventions.md §Gains and stiffness):
//! a ramp moves K_P from its value at the ramp's start to a target, so the arm never feels
//! a step in stiffness, along one of two [`RampShape`]s: a quintic smoothstep (C², zero
//! slope and curvature at both ends) for the ramps partners follow, or a straight line,
//! the shortest ramp a torque-rate budget allows, for the answer to a step. K_D follows
//! K_P (2ζ·sqrtm of its symmetric part, critical damping of the unit-mass error dynamics
//! of eq. (12) for ζ = 1) unless a fixed K_D was configured.
//!
//! Gains are fixed-size `Matrix6` for the task-space controllers (rows `[v; ω]`, base
//! axes: [`TaskSchedule`], [`TaskGains`]) and n×n `DMatrix` for the joint controller
//! ([`JointSchedule`]); the schedule is one generic type over [`GainMatrix`].

use nalgebra::{DMatrix, DVector, Matrix6, SymmetricEigen};
use std::cell::RefCell;
use std::fmt::Debug;

use crate::error::ControlError;

/// Peak of the quintic smoothstep's derivative, s'(½) = 15/8: the ramp's fastest rate is
/// this times the average rate.
pub const SMOOTHSTEP_PEAK_RATE: f64 = 1.875;

/// How a gain ramp moves from its start to its target (u: the fraction of its duration).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum RampShape {
    /// The quintic smoothstep 10u³ − 15u⁴ + 6u⁵ ([`smoothstep`]): C², so a partner that
    /// joins it a few milliseconds late (the coordinator's command lead) has missed
    /// almost nothing of it; steepest at 15/8 of its mean slope.
    #[default]
    Smooth,
    /// u: at its mean slope throughout. Under a torque-rate budget b it is the shortest
    /// ramp, |Δτ|/b against the smoothstep's 1.875 |Δτ|/b, for answering a step nobody
    /// announced (the arm's torque rate is what a Panda limits, not its derivative).
    Linear,
}

impl RampShape {
    /// The fraction of the way at fraction `u` of the ramp's duration (clamped to [0, 1]).
    pub fn at(self, u: f64) -> f64 {
        match self {
            RampShape::Smooth => smoothstep(u),
            RampShape::Linear => u.clamp(0.0, 1.0),
        }
    }

    /// The steepest slope over the mean slope: the ramp's fastest rate is this times
    /// change/duration.
    pub fn peak_rate(self) -> f64 {
        match self {
            RampShape::Smooth => SMOOTHSTEP_PEAK_RATE,
            RampShape::Linear => 1.0,
        }
    }
}

/// Segments kept behind the current time, so that looking slightly into the past works.
const KEPT_PAST_SEGMENTS: usize = 1;

/// Ramps a schedule has room for before it allocates.
const SEGMENT_CAPACITY: usize = 8;

/// A proportional gain as configured: k·I, a diagonal, or a full matrix.
#[derive(Clone, Debug, PartialEq)]
pub enum KpSpec {
    /// k·I (1/s² for the computed-torque laws, N/m and N·m/rad for the quasi-static one).
    Scalar(f64),
    /// diag(k₁ … k_dim).
    Diagonal(DVector<f64>),
    /// A full matrix; only its symmetric part needs to be positive definite.
    Full(DMatrix<f64>),
}

impl KpSpec {
    /// The gain as a `dim`×`dim` matrix, validated (finite, positive-definite symmetric part).
    pub fn to_matrix(&self, dim: usize, what: &str) -> Result<DMatrix<f64>, ControlError> {
        let m = match self {
            KpSpec::Scalar(k) => DMatrix::identity(dim, dim) * *k,
            KpSpec::Diagonal(d) => {
                if d.len() != dim {
                    return Err(ControlError::Dimension {
                        what: format!("the diagonal of {what}"),
                        expected: format!("{dim} entries"),
                        got: format!("{} entries", d.len()),
                    });
                }
                DMatrix::from_diagonal(d)
            }
            KpSpec::Full(m) => m.clone(),
        };
        validate_gain(what, &m, dim)?;
        Ok(m)
    }

    /// The gain as a task-space 6×6 matrix, validated.
    pub fn to_matrix6(&self, what: &str) -> Result<Matrix6<f64>, ControlError> {
        Matrix6::from_dmatrix(&self.to_matrix(6, what)?)
    }
}

/// A gain matrix the schedule can ramp: `Matrix6` (task space) or `DMatrix` (joint space).
pub trait GainMatrix: Clone + Debug + PartialEq + Send + Sync + 'static {
    /// Its size (6 for task space, n for joint space).
    fn dim(&self) -> usize;
    /// The largest |entry| of `self − other`.
    fn distance(&self, other: &Self) -> f64;
    /// `self + (to − self)·s`.
    fn lerp(&self, to: &Self, s: f64) -> Self;
    /// `self·s`.
    fn scaled(&self, s: f64) -> Self;
    /// Principal square root, [`sqrtm`].
    fn sqrtm(&self) -> Self;
    /// As a `DMatrix` (validation, reports).
    fn to_dmatrix(&self) -> DMatrix<f64>;
    /// `self ← from`, in place when the sizes agree (no allocation then).
    fn assign(&mut self, from: &Self);
    /// `out ← self + (to − self)·s`, entry by entry as [`GainMatrix::lerp`].
    fn lerp_into(&self, to: &Self, s: f64, out: &mut Self);
    /// `self ← self·s`.
    fn scale_mut(&mut self, s: f64);
    /// `out ←` [`GainMatrix::sqrtm`] of `self`.
    fn sqrtm_into(&self, out: &mut Self);
    /// [`validate_gain`] of `self` as a `dim`×`dim` gain.
    fn validate(&self, what: &str, dim: usize) -> Result<(), ControlError>;
    /// From a `DMatrix` of its size; `Dimension` otherwise.
    fn from_dmatrix(m: &DMatrix<f64>) -> Result<Self, ControlError>;
}

/// The arithmetic both gain matrices share, written once.
macro_rules! gain_matrix_arithmetic {
    () => {
        fn distance(&self, other: &Self) -> f64 {
            (self - other).amax()
        }
        fn lerp(&self, to: &Self, s: f64) -> Self {
            self + (to - self) * s
        }
        fn scaled(&self, s: f64) -> Self {
            self * s
        }
        fn lerp_into(&self, to: &Self, s: f64, out: &mut Self) {
            out.assign(self);
            for (o, t) in out.iter_mut().zip(to.iter()) {
                *o += (t - *o) * s;
            }
        }
        fn scale_mut(&mut self, s: f64) {
            *self *= s;
        }
    };
}

impl GainMatrix for Matrix6<f64> {
    fn dim(&self) -> usize {
        6
    }
    gain_matrix_arithmetic!();
    fn sqrtm(&self) -> Self {
        sqrtm6(self)
    }
    fn to_dmatrix(&self) -> DMatrix<f64> {
        DMatrix::from_column_slice(6, 6, self.as_slice())
    }
    fn assign(&mut self, from: &Self) {
        *self = *from;
    }
    fn sqrtm_into(&self, out: &mut Self) {
        *out = sqrtm6(self);
    }
    fn validate(&self, what: &str, dim: usize) -> Result<(), ControlError> {
        if dim != 6 {
            return validate_gain(what, &self.to_dmatrix(), dim);
        }
        // On the stack, so that a ramp set between two ticks does not allocate.
        if let Some(i) = self.iter().position(|x| !x.is_finite()) {
            return Err(ControlError::NonFinite {
                what: format!("{what}[{}, {}]", i % 6, i / 6),
            });
        }
        let min_real_part = min_eigenvalue_real_part6(self).unwrap_or(f64::NAN);
        if min_real_part.is_nan() || min_real_part <= 0.0 {
            return Err(ControlError::NotPositiveGain {
                what: what.to_string(),
                min_real_part,
            });
        }
        Ok(())
    }
    fn from_dmatrix(m: &DMatrix<f64>) -> Result<Self, ControlError> {
        if m.shape() != (6, 6) {
            return Err(ControlError::Dimension {
                what: "task-space gain".into(),
                expected: "6×6".into(),
                got: format!("{}×{}", m.nrows(), m.ncols()),
            });
        }
        Ok(Matrix6::from_column_slice(m.as_slice()))
    }
}

impl GainMatrix for DMatrix<f64> {
    fn dim(&self) -> usize {
        self.nrows()
    }
    gain_matrix_arithmetic!();
    fn sqrtm(&self) -> Self {
        sqrtm(self)
    }
    fn to_dmatrix(&self) -> DMatrix<f64> {
        self.clone()
    }
    fn assign(&mut self, from: &Self) {
        if self.shape() == from.shape() {
            self.copy_from(from);
        } else {
            *self = from.clone();
        }
    }
    fn sqrtm_into(&self, out: &mut Self) {
        // A diagonal gain (k·I, a diagonal K_Pq, and every ramp between two) has the
        // diagonal of square roots as its root: in place. Others allocate in the
        // eigen-decomposition or the Denman–Beavers iteration.
        let n = self.nrows();
        let diagonal = (0..n).all(|j| (0..n).all(|i| i == j || self[(i, j)] == 0.0));
        if !diagonal {
            *out = sqrtm(self);
            return;
        }
        if out.shape() != self.shape() {
            *out = DMatrix::zeros(n, n);
        }
        out.fill(0.0);
        for i in 0..n {
            out[(i, i)] = self[(i, i)].max(0.0).sqrt();
        }
    }
    fn validate(&self, what: &str, dim: usize) -> Result<(), ControlError> {
        validate_gain(what, self, dim)
    }
    fn from_dmatrix(m: &DMatrix<f64>) -> Result<Self, ControlError> {
        Ok(m.clone())
    }
}

/// K_P and K_D at one instant.
#[derive(Clone, Debug, PartialEq)]
pub struct Gains<M = Matrix6<f64>> {
    pub kp: M,
    pub kd: M,
}

/// Task-space gains K_Px, K_Dx (6×6, base axes).
pub type TaskGains = Gains<Matrix6<f64>>;
/// Joint-space gains K_Pq, K_Dq (n×n).
pub type JointGains = Gains<DMatrix<f64>>;

/// How K_D is chosen.
#[derive(Clone, Debug, PartialEq)]
pub enum Damping<M = Matrix6<f64>> {
    /// K_D = 2ζ·sqrtm(K_P), recomputed as K_P ramps; ζ = 1 is critical damping of the
    /// unit-mass error dynamics of eqs. (4) and (12).
    Ratio(f64),
    /// A fixed K_D, kept while K_P ramps.
    Fixed(M),
}

impl<M> Default for Damping<M> {
    fn default() -> Self {
        Damping::Ratio(1.0)
    }
}

/// A request to move K_P to `target_kp`, starting at `start` (s, controller time) over
/// `duration` (s), along `shape`.
#[derive(Clone, Debug, PartialEq)]
pub struct GainRamp<M = Matrix6<f64>> {
    pub target_kp: M,
    pub start: f64,
    pub duration: f64,
    pub shape: RampShape,
}

impl<M> GainRamp<M> {
    /// A smooth ramp ([`RampShape::Smooth`]).
    pub fn new(target_kp: M, start: f64, duration: f64) -> Self {
        Self {
            target_kp,
            start,
            duration,
            shape: RampShape::Smooth,
        }
    }

    pub fn with_shape(self, shape: RampShape) -> Self {
        Self { shape, ..self }
    }
}

/// The ramp as it will run: the start may move to the present (a ramp announced too
/// late) and the duration may stretch (the rate limit).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ScheduledRamp {
    pub start: f64,
    pub duration: f64,
}

impl ScheduledRamp {
    pub fn end(&self) -> f64 {
        self.start + self.duration
    }
}

#[derive(Clone, Debug)]
struct Segment<M> {
    t0: f64,
    t1: f64,
    k0: M,
    k1: M,
    shape: RampShape,
}

impl<M: GainMatrix> Segment<M> {
    fn eval(&self, t: f64) -> M {
        if t >= self.t1 {
            return self.k1.clone();
        }
        let s = self.shape.at((t - self.t0) / (self.t1 - self.t0));
        self.k0.lerp(&self.k1, s)
    }
}

/// The quintic smoothstep 10u³ − 15u⁴ + 6u⁵ on [0, 1]: C², monotone, zero slope and
/// curvature at both ends.
pub fn smoothstep(u: f64) -> f64 {
    let u = u.clamp(0.0, 1.0);
    u * u * u * (10.0 + u * (-15.0 + 6.0 * u))
}

/// K_P as a function of time: piecewise ramps ([`RampShape`]), continuous by construction.
#[derive(Clone, Debug)]
pub struct GainSchedule<M = Matrix6<f64>> {
    dim: usize,
    /// K_P before the first kept segment.
    base: M,
    /// Ramps in increasing start time; each starts from the value the previous ones give.
    segments: Vec<Segment<M>>,
    damping: Damping<M>,
    /// Largest allowed |dK_P,ij/dt| (gain units per second).
    max_rate: Option<f64>,
    /// Latest controller time seen; a ramp never starts before it.
    now: f64,
    /// The last K_P and its K_D = 2ζ·sqrtm(K_P): K_P is constant outside ramps, and the
    /// principal root of a non-symmetric compensated K_P (Denman–Beavers) cost more than
    /// the rest of a control cycle.
    kd_cache: RefCell<Option<(M, M)>>,
}

/// The schedule of a task-space controller (6×6, base axes).
pub type TaskSchedule = GainSchedule<Matrix6<f64>>;
/// The schedule of the joint controller (n×n).
pub type JointSchedule = GainSchedule<DMatrix<f64>>;

impl<M: GainMatrix> GainSchedule<M> {
    /// A constant K_P until a ramp is set.
    pub fn new(kp: M, damping: Damping<M>, max_rate: Option<f64>) -> Result<Self, ControlError> {
        let dim = kp.dim();
        kp.validate("K_P", dim)?;
        match &damping {
            Damping::Ratio(z) => {
                if !(z.is_finite() && *z > 0.0) {
                    return Err(ControlError::InvalidParameter {
                        what: "damping ratio",
                        value: *z,
                        reason: "must be finite and positive",
                    });
                }
            }
            Damping::Fixed(kd) => kd.validate("K_D", dim)?,
        }
        if let Some(r) = max_rate
            && !(r.is_finite() && r > 0.0)
        {
            return Err(ControlError::InvalidParameter {
                what: "maximum gain rate",
                value: r,
                reason: "must be finite and positive",
            });
        }
        Ok(Self {
            dim,
            base: kp,
            // Room for the ramps a schedule holds at once (the one under way and a few
            // queued), so that setting one between two ticks does not allocate.
            segments: Vec::with_capacity(SEGMENT_CAPACITY),
            kd_cache: RefCell::new(None),
            damping,
            max_rate,
            now: f64::NEG_INFINITY,
        })
    }

    /// Size of the gain matrices (6 for task space, n for joint space).
    pub fn dim(&self) -> usize {
        self.dim
    }

    pub fn damping(&self) -> &Damping<M> {
        &self.damping
    }

    pub fn max_rate(&self) -> Option<f64> {
        self.max_rate
    }

    /// [`GainSchedule::kp_at`] into `out`.
    pub fn kp_into(&self, t: f64, out: &mut M) {
        match self.segments.iter().rev().find(|s| t >= s.t0) {
            Some(seg) if t >= seg.t1 => out.assign(&seg.k1),
            Some(seg) => {
                let s = seg.shape.at((t - seg.t0) / (seg.t1 - seg.t0));
                seg.k0.lerp_into(&seg.k1, s, out);
            }
            None => out.assign(&self.base),
        }
    }

    /// [`GainSchedule::gains_at`] into `out`: no allocation while K_D comes from the
    /// cache, is fixed, or is the root of a diagonal or a 6×6 K_P.
    pub fn gains_into(&self, t: f64, out: &mut Gains<M>) {
        self.kp_into(t, &mut out.kp);
        self.kd_into(&out.kp, &mut out.kd);
    }

    /// [`GainSchedule::kd_for`] into `out`.
    pub fn kd_into(&self, kp: &M, out: &mut M) {
        match &self.damping {
            Damping::Ratio(z) => {
                let mut cache = self.kd_cache.borrow_mut();
                match cache.as_mut() {
                    Some((k, d)) => {
                        if k != kp {
                            kp.sqrtm_into(d);
                            d.scale_mut(2.0 * z);
                            k.assign(kp);
                        }
                        out.assign(d);
                    }
                    None => {
                        let d = kp.sqrtm().scaled(2.0 * z);
                        out.assign(&d);
                        *cache = Some((kp.clone(), d));
                    }
                }
            }
            Damping::Fixed(kd) => out.assign(kd),
        }
    }

    /// K_P at time `t` (s).
    pub fn kp_at(&self, t: f64) -> M {
        match self.segments.iter().rev().find(|s| t >= s.t0) {
            Some(seg) => seg.eval(t),
            None => self.base.clone(),
        }
    }

    /// K_P and K_D at time `t` (s).
    pub fn gains_at(&self, t: f64) -> Gains<M> {
        let kp = self.kp_at(t);
        let kd = self.kd_for(&kp);
        Gains { kp, kd }
    }

    /// The K_D its damping rule gives K_P `kp`.
    pub fn kd_for(&self, kp: &M) -> M {
        match &self.damping {
            Damping::Ratio(z) => {
                let mut cache = self.kd_cache.borrow_mut();
                match cache.as_ref() {
                    Some((k, d)) if k == kp => d.clone(),
                    _ => {
                        let d = kp.sqrtm().scaled(2.0 * z);
                        *cache = Some((kp.clone(), d.clone()));
                        d
                    }
                }
            }
            Damping::Fixed(kd) => kd.clone(),
        }
    }

    /// The end of the last ramp (−∞ when none was set): after it K_P is constant.
    pub fn settled_after(&self) -> f64 {
        self.segments.last().map_or(f64::NEG_INFINITY, |s| s.t1)
    }

    /// Schedules a ramp. It starts from the value K_P has at its start (so replacing an
    /// unfinished ramp does not jump), never before the latest controller time (a ramp
    /// announced late starts now rather than jumping to where it would be), and lasts at
    /// least long enough to respect the rate limit.
    pub fn set_ramp(&mut self, ramp: GainRamp<M>) -> Result<ScheduledRamp, ControlError> {
        ramp.target_kp.validate("target K_P", self.dim)?;
        if !ramp.start.is_finite() {
            return Err(ControlError::NonFinite {
                what: "ramp start".into(),
            });
        }
        if !(ramp.duration.is_finite() && ramp.duration >= 0.0) {
            return Err(ControlError::InvalidParameter {
                what: "ramp duration",
                value: ramp.duration,
                reason: "must be finite and ≥ 0 s",
            });
        }
        let start = ramp.start.max(self.now);
        let k0 = self.kp_at(start);
        let mut duration = ramp.duration;
        if let Some(rate) = self.max_rate {
            let step = ramp.target_kp.distance(&k0);
            duration = duration.max(ramp.shape.peak_rate() * step / rate);
        }
        self.segments.retain(|s| s.t0 < start);
        self.segments.push(Segment {
            t0: start,
            t1: start + duration,
            k0,
            k1: ramp.target_kp,
            shape: ramp.shape,
        });
        Ok(ScheduledRamp { start, duration })
    }

    /// Moves the present to `t` and forgets ramps that can no longer matter.
    pub fn advance(&mut self, t: f64) {
        if t > self.now {
            self.now = t;
        }
        while self.segments.len() > KEPT_PAST_SEGMENTS && self.segments[1].t0 <= self.now {
            self.segments.remove(0);
            self.base.assign(&self.segments[0].k0);
        }
    }
}

/// Checks that `m` is `dim`×`dim`, finite, and a positive gain: every eigenvalue has a
/// positive real part. The symmetric part need not be definite — a compensating gain
/// K_Px = Λ⁻¹ S (S the SPD stiffness to add, docs/team-model.md §Compensation) is neither
/// symmetric nor has a definite symmetric part, yet its eigenvalues are those of
/// Λ^{-1/2} S Λ^{-1/2} > 0 and the arm's physical stiffness Λ K_Px and damping Λ K_Dx stay
/// symmetric positive definite.
pub fn validate_gain(what: &str, m: &DMatrix<f64>, dim: usize) -> Result<(), ControlError> {
    if m.nrows() != dim || m.ncols() != dim {
        return Err(ControlError::Dimension {
            what: what.to_string(),
            expected: format!("{dim}×{dim}"),
            got: format!("{}×{}", m.nrows(), m.ncols()),
        });
    }
    if let Some(i) = m.iter().position(|x| !x.is_finite()) {
        return Err(ControlError::NonFinite {
            what: format!("{what}[{}, {}]", i % dim, i / dim),
        });
    }
    let min_real_part = dyad_deviation::min_eigenvalue_real_part(m).unwrap_or(f64::NAN);
    if min_real_part.is_nan() || min_real_part <= 0.0 {
        return Err(ControlError::NotPositiveGain {
            what: what.to_string(),
            min_real_part,
        });
    }
    Ok(())
}

/// (K + Kᵀ)/2: the part of a gain that stores energy; its skew part only rotates forces.
pub fn symmetric_part(m: &DMatrix<f64>) -> DMatrix<f64> {
    (m + m.transpose()) * 0.5
}

/// Principal square root of a positive gain: for k·I it is √k·I, and K_D = 2·sqrtm(K_P)
/// critically damps every mode of ε̈ + K_D ε̇ + K_P ε = 0 (the modes of K_P are those of
/// K_D). Symmetric gains go through the symmetric eigen-decomposition; others through the
/// Denman–Beavers iteration, which converges quadratically for matrices without
/// eigenvalues on the closed negative real axis — every positive gain.
pub fn sqrtm(m: &DMatrix<f64>) -> DMatrix<f64> {
    if (m - m.transpose()).amax() <= 1e-12 * m.amax() {
        return sqrtm_sym(m);
    }
    let n = m.nrows();
    let (mut y, mut z) = (m.clone(), DMatrix::identity(n, n));
    for _ in 0..100 {
        let (Some(yi), Some(zi)) = (y.clone().try_inverse(), z.clone().try_inverse()) else {
            break;
        };
        let y_next = (&y + zi) * 0.5;
        z = (&z + yi) * 0.5;
        let change = (&y_next - &y).amax();
        y = y_next;
        if change <= 1e-15 * y.amax() {
            break;
        }
    }
    y
}

/// [`dyad_deviation::min_eigenvalue_real_part`] of a 6×6 gain, on the stack.
fn min_eigenvalue_real_part6(m: &Matrix6<f64>) -> Option<f64> {
    let scale = m.norm().max(1.0);
    [1.0, 1e3, 1e6].into_iter().find_map(|k| {
        let schur = nalgebra::Schur::try_new(*m, k * f64::EPSILON * scale, 10_000)?;
        Some(
            schur
                .complex_eigenvalues()
                .iter()
                .map(|l| l.re)
                .fold(f64::INFINITY, f64::min),
        )
    })
}

/// [`sqrtm`] of a task-space gain, on the stack.
pub fn sqrtm6(m: &Matrix6<f64>) -> Matrix6<f64> {
    if (m - m.transpose()).amax() <= 1e-12 * m.amax() {
        let eig = SymmetricEigen::new((m + m.transpose()) * 0.5);
        let sqrt = eig.eigenvalues.map(|l| l.max(0.0).sqrt());
        return eig.eigenvectors * Matrix6::from_diagonal(&sqrt) * eig.eigenvectors.transpose();
    }
    let (mut y, mut z) = (*m, Matrix6::identity());
    for _ in 0..100 {
        let (Some(yi), Some(zi)) = (y.try_inverse(), z.try_inverse()) else {
            break;
        };
        let y_next = (y + zi) * 0.5;
        z = (z + yi) * 0.5;
        let change = (y_next - y).amax();
        y = y_next;
        if change <= 1e-15 * y.amax() {
            break;
        }
    }
    y
}

/// Principal square root of the symmetric part of `m` (eigenvalues clipped at 0).
pub fn sqrtm_sym(m: &DMatrix<f64>) -> DMatrix<f64> {
    let eig = SymmetricEigen::new(symmetric_part(m));
    let sqrt = eig.eigenvalues.map(|l| l.max(0.0).sqrt());
    &eig.eigenvectors * DMatrix::from_diagonal(&sqrt) * eig.eigenvectors.transpose()
}
