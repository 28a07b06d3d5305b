use super::*;

/// Both halves of a positivity rule, as a message's two passes run them.
fn positive<const N: usize>(p: Positivity, what: &str, m: &[[f64; N]; N]) -> Result<(), Rejection> {
    p.cheap(what, m)?;
    p.costly(what, m)
}

fn spd<const N: usize>(what: &str, m: &[[f64; N]; N]) -> Result<(), Rejection> {
    positive(Positivity::Definite, what, m)
}

fn sym_psd<const N: usize>(what: &str, m: &[[f64; N]; N]) -> Result<(), Rejection> {
    positive(Positivity::Semidefinite, what, m)
}

fn positive_eigen_real<const N: usize>(
    what: &str,
    m: &[[f64; N]; N],
    strict: bool,
) -> Result<(), Rejection> {
    let p = if strict {
        Positivity::PositiveReal
    } else {
        Positivity::NonNegativeReal
    };
    positive(p, what, m)
}

#[test]
fn cheap_halves_do_not_decompose() {
    // Symmetric, finite, indefinite: the cheap half passes, the costly half refuses.
    let mut a = [[0.0; 3]; 3];
    a[0][0] = 1.0;
    a[1][1] = -1.0;
    a[2][2] = 1.0;
    for p in [
        Positivity::Definite,
        Positivity::Semidefinite,
        Positivity::PositiveReal,
    ] {
        assert!(p.cheap("a", &a).is_ok(), "{p:?}");
        assert_eq!(
            p.costly("a", &a).unwrap_err().reason,
            RejectReason::NotPositive,
            "{p:?}"
        );
        assert!(p.check(Pass::Cheap, "a", &a).is_ok());
        assert!(p.check(Pass::Costly, "a", &a).is_err());
    }
    // The cheap half is where symmetry and finiteness are refused.
    a[0][1] = 3.0;
    assert_eq!(
        Positivity::Semidefinite.cheap("a", &a).unwrap_err().reason,
        RejectReason::NotSymmetric
    );
    assert!(Positivity::PositiveReal.cheap("a", &a).is_ok());
    a[2][2] = f64::NAN;
    assert_eq!(
        Positivity::PositiveReal.cheap("a", &a).unwrap_err().reason,
        RejectReason::NonFinite
    );
    // The costly half alone still refuses a non-finite matrix instead of iterating.
    assert_eq!(
        Positivity::PositiveReal.costly("a", &a).unwrap_err().reason,
        RejectReason::NonFinite
    );
}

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
