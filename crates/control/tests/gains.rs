//! Gain ramps: end values, smoothness, rate limit, replacement without a jump, K_D
//! following K_P, validation; through a controller too.

mod common;

use common::*;
use dyad_control::{
    ArmController, ControlError, ControllerKind, ControllerOptions, Damping, GainRamp,
    GainSchedule, JointSchedule, KpSpec, RampShape, ScheduleMut, ScheduleRef, build_controller,
    smoothstep, sqrtm,
};
use nalgebra::{DMatrix, DVector, Matrix6};

fn k6(k: f64) -> DMatrix<f64> {
    DMatrix::identity(6, 6) * k
}

/// The schedule is generic over its matrix; these tests run it on n×n ones (the joint
/// controller's), `ramps_through_a_controller` on the task-space 6×6 ones.
fn schedule(k: f64, max_rate: Option<f64>) -> JointSchedule {
    GainSchedule::new(k6(k), Damping::Ratio(1.0), max_rate).expect("schedule")
}

/// Samples K_P[0,0] (and the full matrix) on [t0, t1] every dt.
fn samples(s: &JointSchedule, t0: f64, t1: f64, dt: f64) -> Vec<(f64, DMatrix<f64>)> {
    let n = ((t1 - t0) / dt).round() as usize;
    (0..=n)
        .map(|k| {
            let t = t0 + k as f64 * dt;
            (t, s.kp_at(t))
        })
        .collect()
}

/// Before the start: the old value; at the start: the old value; half-way: the mean
/// (smoothstep(½) = ½); at and after the end: the target.
#[test]
fn ramp_has_the_right_start_middle_and_end() {
    let mut s = schedule(500.0, None);
    let r = s
        .set_ramp(GainRamp::new(k6(250.0), 1.0, 0.5))
        .expect("ramp");
    assert_eq!((r.start, r.duration), (1.0, 0.5));
    assert_eq!(s.kp_at(0.0), k6(500.0));
    assert_eq!(s.kp_at(1.0), k6(500.0));
    assert!((s.kp_at(1.25) - k6(375.0)).amax() < 1e-12);
    assert_eq!(s.kp_at(1.5), k6(250.0));
    assert_eq!(s.kp_at(10.0), k6(250.0));
    assert_eq!(s.settled_after(), 1.5);
}

/// Every entry moves monotonically; the rate is continuous (C¹), zero at both ends, and
/// peaks at 15/8 of the average rate.
#[test]
fn ramp_is_monotone_and_smooth() {
    let mut s = schedule(500.0, None);
    let mut target = k6(250.0);
    target[(0, 1)] = 40.0;
    target[(1, 0)] = -40.0;
    s.set_ramp(GainRamp::new(target.clone(), 0.0, 1.0))
        .expect("ramp");
    let dt = 1e-4;
    let xs = samples(&s, -0.01, 1.01, dt);
    let mut last_rate: Option<f64> = None;
    let mut peak: f64 = 0.0;
    for w in xs.windows(2) {
        let d = &w[1].1 - &w[0].1;
        // monotone towards the target, entry by entry
        for (di, (t, k0)) in d.iter().zip(target.iter().zip(k6(500.0).iter())) {
            assert!(di * (t - k0) >= -1e-12);
        }
        let rate = d[(0, 0)] / dt;
        if let Some(prev) = last_rate {
            // C¹: the rate changes by O(dt) between samples
            assert!(
                (rate - prev).abs() < 250.0 * 6.0 * dt * 10.0,
                "rate jump {prev} → {rate}"
            );
        }
        last_rate = Some(rate);
        peak = peak.max(rate.abs());
    }
    let avg = 250.0;
    assert!(
        (peak / avg - 1.875).abs() < 1e-3,
        "peak/avg = {}",
        peak / avg
    );
    // zero slope at both ends
    let start_rate = (s.kp_at(dt)[(0, 0)] - s.kp_at(0.0)[(0, 0)]) / dt;
    let end_rate = (s.kp_at(1.0)[(0, 0)] - s.kp_at(1.0 - dt)[(0, 0)]) / dt;
    assert!(start_rate.abs() < 1e-3 && end_rate.abs() < 1e-3);
    assert_eq!(smoothstep(0.0), 0.0);
    assert_eq!(smoothstep(1.0), 1.0);
}

/// A linear ramp moves at its mean rate from its first instant to its last (the shortest
/// ramp under a rate bound), and a rate limit stretches it by that rate, not by the
/// smoothstep's 15/8 of it.
#[test]
fn a_linear_ramp_is_at_its_mean_rate_throughout() {
    let mut s = schedule(500.0, None);
    s.set_ramp(GainRamp::new(k6(250.0), 1.0, 0.5).with_shape(RampShape::Linear))
        .expect("ramp");
    let dt = 1e-4;
    for (t, k) in samples(&s, 1.0, 1.5, dt) {
        let expected = 500.0 - 250.0 * (t - 1.0) / 0.5;
        assert!((k[(0, 0)] - expected).abs() < 1e-9, "{t} s: {}", k[(0, 0)]);
    }
    assert_eq!(s.kp_at(0.9), k6(500.0));
    assert_eq!(s.kp_at(2.0), k6(250.0));
    assert_eq!(RampShape::Linear.peak_rate(), 1.0);
    assert_eq!(RampShape::Smooth.peak_rate(), 1.875);
    let rate = 100.0;
    let mut limited = schedule(500.0, Some(rate));
    let r = limited
        .set_ramp(GainRamp::new(k6(250.0), 0.0, 0.1).with_shape(RampShape::Linear))
        .expect("ramp");
    // The largest entry change, 250, at 100 per s.
    assert!(
        (r.duration - 250.0 / rate).abs() < 1e-12,
        "duration {}",
        r.duration
    );
}

/// A ramp faster than the rate limit is stretched so that no entry of K_P changes faster
/// than the limit; a slow ramp is left alone.
#[test]
fn rate_limit_stretches_fast_ramps() {
    let rate = 100.0;
    let mut s = schedule(500.0, Some(rate));
    let r = s
        .set_ramp(GainRamp::new(k6(250.0), 0.0, 0.1))
        .expect("ramp");
    let expected = 1.875 * 250.0 / rate;
    assert!(
        (r.duration - expected).abs() < 1e-12,
        "duration {}",
        r.duration
    );
    let dt = 1e-3;
    let xs = samples(&s, 0.0, r.end() + 0.1, dt);
    let max_rate = xs
        .windows(2)
        .map(|w| (&w[1].1 - &w[0].1).amax() / dt)
        .fold(0.0, f64::max);
    assert!(max_rate <= rate * (1.0 + 1e-6), "max rate {max_rate}");
    assert!(max_rate > 0.99 * rate);

    let mut slow = schedule(500.0, Some(rate));
    let r = slow
        .set_ramp(GainRamp::new(k6(450.0), 0.0, 5.0))
        .expect("ramp");
    assert_eq!(r.duration, 5.0);
}

/// A new ramp replacing an unfinished one starts from the current value: no jump at the
/// switch; it then reaches its own target. A ramp whose start is already past starts
/// now (no jump to where it would have been).
#[test]
fn replacing_a_ramp_does_not_jump() {
    let mut s = schedule(500.0, None);
    s.set_ramp(GainRamp::new(k6(250.0), 0.0, 1.0))
        .expect("ramp");
    s.advance(0.4);
    let before = s.kp_at(0.4);
    let r = s
        .set_ramp(GainRamp::new(k6(750.0), 0.4, 1.0))
        .expect("ramp");
    assert_eq!(r.start, 0.4);
    let eps = 1e-9;
    assert!((s.kp_at(0.4 - eps) - &before).amax() < 1e-6);
    assert!((s.kp_at(0.4 + eps) - &before).amax() < 1e-6);
    assert_eq!(s.kp_at(1.4), k6(750.0));
    // Monotone from the switch to the new target.
    let xs = samples(&s, 0.4, 1.4, 1e-3);
    assert!(
        xs.windows(2)
            .all(|w| w[1].1[(0, 0)] >= w[0].1[(0, 0)] - 1e-12)
    );

    // Late announcement: start 0.5 s in the past.
    s.advance(1.0);
    let now_value = s.kp_at(1.0);
    let r = s
        .set_ramp(GainRamp::new(k6(300.0), 0.5, 1.0))
        .expect("ramp");
    assert_eq!(r.start, 1.0);
    assert!((s.kp_at(1.0) - &now_value).amax() < 1e-12);
    assert!((s.kp_at(1.0 + 1e-9) - &now_value).amax() < 1e-6);
    assert_eq!(s.kp_at(2.0), k6(300.0));
}

/// K_D = 2·sqrtm(sym K_P) throughout a ramp (2√k·I for k·I); a fixed K_D stays fixed;
/// a damping ratio scales it.
#[test]
fn kd_follows_kp() {
    let mut s = schedule(400.0, None);
    assert!((s.gains_at(0.0).kd - k6(40.0)).amax() < 1e-12);
    let mut target = k6(900.0);
    target[(0, 2)] = 100.0;
    target[(2, 0)] = 60.0;
    s.set_ramp(GainRamp::new(target, 0.0, 1.0)).expect("ramp");
    for t in [0.1, 0.5, 0.9, 2.0] {
        let g = s.gains_at(t);
        let half = &g.kd * 0.5;
        assert!(
            (&half * &half - &g.kp).amax() < 1e-9,
            "(K_D/2)² ≠ K_P at {t}"
        );
    }
    assert!((s.gains_at(0.5).kd - sqrtm(&s.kp_at(0.5)) * 2.0).amax() < 1e-12);

    let kd = k6(30.0);
    let mut fixed =
        GainSchedule::new(k6(400.0), Damping::Fixed(kd.clone()), None).expect("schedule");
    fixed
        .set_ramp(GainRamp::new(k6(100.0), 0.0, 1.0))
        .expect("ramp");
    assert_eq!(fixed.gains_at(0.5).kd, kd);

    let ratio = GainSchedule::new(k6(400.0), Damping::Ratio(0.7), None).expect("schedule");
    assert!((ratio.gains_at(0.0).kd - k6(28.0)).amax() < 1e-12);
}

/// Non-finite entries, wrong sizes, an indefinite symmetric part, a negative or
/// non-finite duration, a non-finite start, a bad rate are all rejected.
#[test]
fn bad_gains_and_ramps_are_rejected() {
    let mut s = schedule(500.0, None);
    let mut nan = k6(500.0);
    nan[(2, 3)] = f64::NAN;
    assert!(matches!(
        s.set_ramp(GainRamp::new(nan, 0.0, 1.0)),
        Err(ControlError::NonFinite { .. })
    ));
    assert!(matches!(
        s.set_ramp(GainRamp::new(DMatrix::identity(7, 7), 0.0, 1.0)),
        Err(ControlError::Dimension { .. })
    ));
    let mut indefinite = k6(500.0);
    indefinite[(4, 4)] = -1.0;
    assert!(matches!(
        s.set_ramp(GainRamp::new(indefinite, 0.0, 1.0)),
        Err(ControlError::NotPositiveGain { .. })
    ));
    // A shear gain like a compensating Λ⁻¹ S: indefinite symmetric part, positive
    // eigenvalues. It is accepted, and K_D = 2·sqrtm(K_P) squares back to 4 K_P.
    let mut shear = k6(500.0);
    shear[(0, 4)] = 5000.0;
    shear[(2, 1)] = -3000.0;
    assert!(s.set_ramp(GainRamp::new(shear.clone(), 0.0, 0.0)).is_ok());
    let kd = s.gains_at(1.0).kd;
    assert!((&kd * &kd - &shear * 4.0).amax() < 1e-9 * shear.amax());
    // A large skew part is fine (eigenvalues 500 ± 2000i)…
    let mut skew = k6(500.0);
    skew[(0, 1)] = 2000.0;
    skew[(1, 0)] = -2000.0;
    assert!(s.set_ramp(GainRamp::new(skew, 0.0, 1.0)).is_ok());
    // …a large symmetric coupling is not.
    let mut coupled = k6(500.0);
    coupled[(0, 1)] = 600.0;
    coupled[(1, 0)] = 600.0;
    assert!(matches!(
        s.set_ramp(GainRamp::new(coupled, 0.0, 1.0)),
        Err(ControlError::NotPositiveGain { .. })
    ));
    assert!(matches!(
        s.set_ramp(GainRamp::new(k6(100.0), 0.0, -1.0)),
        Err(ControlError::InvalidParameter { .. })
    ));
    assert!(matches!(
        s.set_ramp(GainRamp::new(k6(100.0), 0.0, f64::INFINITY)),
        Err(ControlError::InvalidParameter { .. })
    ));
    assert!(matches!(
        s.set_ramp(GainRamp::new(k6(100.0), f64::NAN, 1.0)),
        Err(ControlError::NonFinite { .. })
    ));
    assert!(GainSchedule::new(k6(500.0), Damping::Ratio(1.0), Some(0.0)).is_err());
    assert!(GainSchedule::new(k6(500.0), Damping::Ratio(-1.0), None).is_err());
    assert!(GainSchedule::new(k6(500.0), Damping::Fixed(k6(-1.0)), None).is_err());
    assert!(matches!(
        KpSpec::Diagonal(DVector::from_element(5, 1.0)).to_matrix(6, "K_P"),
        Err(ControlError::Dimension { .. })
    ));
    assert!(KpSpec::Scalar(0.0).to_matrix(6, "K_P").is_err());
}

/// Through the trait: a controller's ramp changes what `task_gains_at` and the torque
/// see, the joint controller ramps n×n gains through its schedule and refuses a task-space
/// ramp, and another controller's gains can be copied only within one space.
#[test]
fn ramps_through_a_controller() {
    let q = q_ref();
    let zero = DVector::zeros(7);
    let build = |kind, kp| {
        build_controller(kind, panda(), &q, kp, &ControllerOptions::default()).expect("controller")
    };
    let k6 = |k: f64| Matrix6::identity() * k;
    let mut c = build(ControllerKind::Cartesian, KpSpec::Scalar(500.0));
    c.set_task_ramp(GainRamp::new(k6(250.0), 2.0, 0.5))
        .expect("ramp");
    let at = |c: &dyn ArmController, t| c.task_gains_at(t).expect("task gains");
    assert_eq!(at(c.as_ref(), 1.0).kp, k6(500.0));
    assert_eq!(at(c.as_ref(), 3.0).kp, k6(250.0));
    assert!((at(c.as_ref(), 3.0).kd - k6(2.0 * 250f64.sqrt())).amax() < 1e-12);
    assert_eq!(c.gain_dim(), 6);
    c.torque(0.0, &q, &zero).expect("torque");

    let mut j = build(
        ControllerKind::Joint,
        KpSpec::Diagonal(DVector::from_element(7, 100.0)),
    );
    assert!(j.task_gains_at(0.0).is_none());
    assert!(matches!(
        j.set_task_ramp(GainRamp::new(k6(250.0), 0.0, 1.0)),
        Err(ControlError::NotTaskSpace { .. })
    ));
    let ScheduleMut::Joint(s) = j.gain_schedule_mut() else {
        panic!("the joint controller's gains are n×n");
    };
    s.set_ramp(GainRamp::new(DMatrix::identity(7, 7) * 50.0, 0.0, 1.0))
        .expect("ramp");
    let ScheduleRef::Joint(s) = j.gain_schedule() else {
        panic!("the joint controller's gains are n×n");
    };
    assert_eq!(s.kp_at(1.0), DMatrix::identity(7, 7) * 50.0);
    assert_eq!(j.gain_dim(), 7);

    // Copying gains: within a space, the K_P in force then; across spaces, refused.
    let mut copy = build(ControllerKind::Cartesian, KpSpec::Scalar(100.0));
    copy.hold_gains_of(c.gain_schedule(), 3.0).expect("copy");
    assert_eq!(at(copy.as_ref(), 0.0).kp, k6(250.0));
    assert!(matches!(
        copy.hold_gains_of(j.gain_schedule(), 1.0),
        Err(ControlError::Dimension { .. })
    ));
}
