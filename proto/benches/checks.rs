//! What `decode` costs per message (issue "A burst of bad messages must not silence the
//! team"): a valid GainCommand and PartnerState (parse + every check, eigenvalues
//! included), and one representative refused message per reason `decode` can give on its
//! own. A refusal for a cheap reason must not pay for an eigen-decomposition, even when
//! the message also carries a matrix that is not positive. Run:
//! `cargo bench -p dyad-proto --bench checks` (criterion's report, then one summary line
//! per case).

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::Criterion;
use dyad_proto::*;
use serde_json::Value;

const README: &str = include_str!("../README.md");

/// The first ```json block after `marker` in the README.
fn block(marker: &str) -> String {
    let at = README
        .find(marker)
        .unwrap_or_else(|| panic!("README has no {marker}"));
    let rest = &README[at..];
    let start = rest.find("```json\n").expect("a json block") + "```json\n".len();
    let end = rest[start..].find("```").expect("the block's end");
    rest[start..start + end].to_string()
}

fn tweak(json: &str, f: impl FnOnce(&mut Value)) -> Vec<u8> {
    let mut v: Value = serde_json::from_str(json).expect("README JSON");
    f(&mut v);
    v.to_string().into_bytes()
}

struct Case {
    name: &'static str,
    /// `None` for a valid message.
    reason: Option<RejectReason>,
    bytes: Vec<u8>,
    decode: fn(&[u8]) -> Result<(), Rejection>,
}

fn as_msg<T: Message>(b: &[u8]) -> Result<(), Rejection> {
    decode::<T>(b).map(|m| {
        black_box(&m);
    })
}

/// The README's valid GainCommand and PartnerState, which the cases change, and a K_Px
/// with a negative eigenvalue.
type Examples<'a> = (&'a String, &'a String, &'a Value);

fn case(
    name: &'static str,
    reason: Option<RejectReason>,
    bytes: Vec<u8>,
    decode: fn(&[u8]) -> Result<(), Rejection>,
) -> Case {
    Case {
        name,
        reason,
        bytes,
        decode,
    }
}

fn cases() -> Vec<Case> {
    let gains = block("<!-- example: GainCommand -->");
    let state = block("<!-- example: PartnerState -->");
    let indefinite = serde_json::json!([
        [500, 0, 0, 0, 0, 0],
        [0, 500, 0, 0, 0, 0],
        [0, 0, -5, 0, 0, 0],
        [0, 0, 0, 500, 0, 0],
        [0, 0, 0, 0, 500, 0],
        [0, 0, 0, 0, 0, 500]
    ]);
    let e = (&gains, &state, &indefinite);
    let mut cases = decoding_cases(e);
    cases.extend(matrix_cases(e));
    cases.extend(bound_cases(e));
    cases
}

/// The valid messages, and what decoding itself refuses: malformed JSON, another schema, a
/// number JSON cannot carry, a matrix of the wrong size.
fn decoding_cases((gains, state, _): Examples<'_>) -> Vec<Case> {
    use RejectReason::*;
    let (g, s) = (as_msg::<GainCommand>, as_msg::<PartnerState>);
    vec![
        case("valid GainCommand", None, gains.clone().into_bytes(), g),
        case(
            "valid PartnerState (robot)",
            None,
            state.clone().into_bytes(),
            s,
        ),
        case(
            "malformed: GainCommand, misspelt field",
            Some(Malformed),
            tweak(gains, |v| {
                let r = v["reason"].take();
                v.as_object_mut().unwrap().remove("reason");
                v["reasn"] = r;
            }),
            g,
        ),
        case(
            "malformed: not JSON",
            Some(Malformed),
            gains.replace("\"kp\"", "kp").into_bytes(),
            g,
        ),
        case(
            "malformed: 10000 nested [",
            Some(Malformed),
            "[".repeat(10_000).into_bytes(),
            g,
        ),
        case(
            "schema: GainCommand, schema 2",
            Some(Schema),
            tweak(gains, |v| v["header"]["schema"] = 2.into()),
            g,
        ),
        case(
            "non_finite: GainCommand, kp[5][5] = 1e999",
            Some(NonFinite),
            gains
                .replacen("[10, 20, 0, 0, 0, 750]", "[10, 20, 0, 0, 0, 1e999]", 1)
                .into_bytes(),
            g,
        ),
        case(
            "dimension: GainCommand, 5 rows of kp",
            Some(Dimension),
            tweak(gains, |v| {
                v["kp"].as_array_mut().unwrap().pop();
            }),
            g,
        ),
    ]
}

/// Matrices that are not what they must be: not positive, not symmetric, not a rotation.
fn matrix_cases((gains, state, indefinite): Examples<'_>) -> Vec<Case> {
    use RejectReason::*;
    let (g, s) = (as_msg::<GainCommand>, as_msg::<PartnerState>);
    vec![
        case(
            "not_positive: GainCommand, kp eigenvalue -5",
            Some(NotPositive),
            tweak(gains, |v| v["kp"] = indefinite.clone()),
            g,
        ),
        case(
            "not_positive: PartnerState, apparent_mass indefinite",
            Some(NotPositive),
            tweak(state, |v| v["apparent_mass"] = indefinite.clone()),
            s,
        ),
        case(
            "not_symmetric: PartnerState, apparent_mass",
            Some(NotSymmetric),
            tweak(state, |v| v["apparent_mass"][0][1] = 0.5.into()),
            s,
        ),
        case(
            "not_rotation: PartnerState, base_rotation × 2",
            Some(NotRotation),
            tweak(state, |v| {
                v["base_rotation"] = serde_json::json!([[2, 0, 0], [0, 2, 0], [0, 0, 2]])
            }),
            s,
        ),
    ]
}

/// Values out of bounds (also with a costly fault beside them), bad ids, too large a message.
fn bound_cases((gains, state, indefinite): Examples<'_>) -> Vec<Case> {
    use RejectReason::*;
    let (g, s) = (as_msg::<GainCommand>, as_msg::<PartnerState>);
    vec![
        case(
            "out_of_bounds: GainCommand, ramp_duration -0.5",
            Some(OutOfBounds),
            tweak(gains, |v| v["ramp_duration"] = (-0.5).into()),
            g,
        ),
        case(
            "out_of_bounds + not PD: GainCommand",
            Some(OutOfBounds),
            tweak(gains, |v| {
                v["ramp_duration"] = (-0.5).into();
                v["kp"] = indefinite.clone();
            }),
            g,
        ),
        case(
            "out_of_bounds + not PD: PartnerState, pose_error 1e13",
            Some(OutOfBounds),
            tweak(state, |v| {
                v["pose_error"][0] = 1e13.into();
                v["apparent_mass"] = indefinite.clone();
                v["kp"] = indefinite.clone();
            }),
            s,
        ),
        case(
            "bad_id: GainCommand, target a/b",
            Some(BadId),
            tweak(gains, |v| v["target"] = "a/b".into()),
            g,
        ),
        case(
            "bad_id + not PD: PartnerState, sender a/b",
            Some(BadId),
            tweak(state, |v| {
                v["header"]["sender"] = "a/b".into();
                v["stiffness"] = indefinite.clone();
            }),
            s,
        ),
        case(
            "too_large: 300 KiB",
            Some(TooLarge),
            {
                let mut b = gains.clone().into_bytes();
                b.resize(300 * 1024, b' ');
                b
            },
            g,
        ),
    ]
}

/// Median ns per message over batches of about 20 ms.
fn ns_per_message(c: &Case) -> f64 {
    let mut n = 1u64;
    loop {
        let t = Instant::now();
        for _ in 0..n {
            black_box((c.decode)(black_box(&c.bytes)).ok());
        }
        if t.elapsed() > Duration::from_millis(20) {
            break;
        }
        n *= 2;
    }
    let mut batches: Vec<f64> = (0..15)
        .map(|_| {
            let t = Instant::now();
            for _ in 0..n {
                black_box((c.decode)(black_box(&c.bytes)).ok());
            }
            t.elapsed().as_nanos() as f64 / n as f64
        })
        .collect();
    batches.sort_by(f64::total_cmp);
    batches[batches.len() / 2]
}

fn main() {
    let cases = cases();
    // Each case is what its name says.
    for c in &cases {
        let got = (c.decode)(&c.bytes).err().map(|r| r.reason);
        assert_eq!(got, c.reason, "{}", c.name);
    }

    let mut criterion = Criterion::default()
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(2))
        .configure_from_args();
    {
        let mut group = criterion.benchmark_group("decode");
        for c in &cases {
            group.bench_function(c.name, |b| b.iter(|| (c.decode)(black_box(&c.bytes)).ok()));
        }
        group.finish();
    }
    // The two passes alone, on the valid messages.
    let gains: GainCommand = decode(block("<!-- example: GainCommand -->").as_bytes()).unwrap();
    let state: PartnerState = decode(block("<!-- example: PartnerState -->").as_bytes()).unwrap();
    criterion.bench_function("PartnerState validate_cheap", |b| {
        b.iter(|| black_box(&state).validate_cheap())
    });
    criterion.bench_function("PartnerState validate_costly", |b| {
        b.iter(|| black_box(&state).validate_costly())
    });
    criterion.bench_function("GainCommand validate_cheap", |b| {
        b.iter(|| black_box(&gains).validate_cheap())
    });
    criterion.bench_function("GainCommand validate_costly", |b| {
        b.iter(|| black_box(&gains).validate_costly())
    });
    criterion.final_summary();

    println!("\nsummary: decode (parse + checks), median ns per message");
    println!("{:<56} {:>8} {:>12}", "case", "bytes", "ns/message");
    for c in &cases {
        println!(
            "{:<56} {:>8} {:>12.0}",
            c.name,
            c.bytes.len(),
            ns_per_message(c)
        );
    }
    for (name, f) in [
        (
            "PartnerState validate_cheap (no parse)",
            Box::new(|| state.validate_cheap()) as Box<dyn Fn() -> Result<(), Rejection>>,
        ),
        (
            "PartnerState validate_costly (no parse)",
            Box::new(|| state.validate_costly()),
        ),
        (
            "GainCommand validate_cheap (no parse)",
            Box::new(|| gains.validate_cheap()),
        ),
        (
            "GainCommand validate_costly (no parse)",
            Box::new(|| gains.validate_costly()),
        ),
    ] {
        let n = 20_000;
        let mut batches: Vec<f64> = (0..15)
            .map(|_| {
                let t = Instant::now();
                for _ in 0..n {
                    black_box(f()).ok();
                }
                t.elapsed().as_nanos() as f64 / n as f64
            })
            .collect();
        batches.sort_by(f64::total_cmp);
        println!("{name:<56} {:>8} {:>12.0}", "", batches[batches.len() / 2]);
    }
}
