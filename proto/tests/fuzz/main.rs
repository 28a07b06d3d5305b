//! Property tests of `decode` + `Validate` (issue "Trust on the bus", item 6a): whatever
//! arrives, a receiver neither panics nor overflows its stack, every payload is either a
//! message or a refusal with a reason, what is accepted survives a round trip, and the
//! numbers JSON cannot carry (NaN, ±∞, beyond ±1e12) are never accepted.
//!
//! Inputs: arbitrary bytes, arbitrary UTF-8, JSON-ish token soup, random JSON trees with
//! dyad's field names, and mutations of every README `example:` block (bit flips,
//! truncations, inserted and deleted characters, number substitutions, deleted and
//! duplicated fields, replaced subtrees, nesting-depth bombs, very long strings).
//!
//! `cargo test --release -p dyad-proto --test fuzz` runs 10⁴ cases; the ignored
//! `fuzz_a_million_cases` runs 10⁶ and prints what it found:
//! `cargo test --release -p dyad-proto --test fuzz -- --ignored --nocapture`.
//! Cases are reproducible: the seed is fixed unless `DYAD_FUZZ_SEED` (an integer) is set.

#[path = "../common/mod.rs"]
mod common;

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::fmt::Debug;
use std::time::{Duration, Instant};

use common::{Expect, readme_blocks};
use dyad_proto::*;
use proptest::prelude::*;
use proptest::sample::Index;
use proptest::test_runner::{
    Config, RngAlgorithm, TestCaseError, TestCaseResult, TestRng, TestRunner,
};
use serde_json::Value;

mod inputs;
mod mutate;
mod oracle;

use inputs::*;
use mutate::*;
use oracle::*;

// ---- the suite ----

/// The whole suite, `scale` × 10⁴ cases.
fn suite(scale: u32) -> Vec<Source> {
    let examples = examples();
    let mut sources = Vec::new();
    let mut source = |name: &'static str, run_it: &dyn Fn(&RefCell<Stats>)| {
        let stats = RefCell::new(Stats::default());
        let started = Instant::now();
        run_it(&stats);
        sources.push(Source {
            name,
            stats: stats.into_inner(),
            wall: started.elapsed(),
        });
    };

    // Arbitrary bytes, as every message type.
    source("arbitrary bytes", &|stats| {
        run(
            "arbitrary bytes",
            1000 * scale,
            1,
            proptest::collection::vec(any::<u8>(), 0..512),
            stats,
            |b| check_all(&b, stats, &|| format!("{b:?}")),
        )
    });
    // Arbitrary UTF-8.
    source("arbitrary UTF-8", &|stats| {
        run(
            "arbitrary UTF-8",
            1000 * scale,
            2,
            any::<String>(),
            stats,
            |s| check_all(s.as_bytes(), stats, &|| format!("{s:?}")),
        )
    });
    // JSON-ish token soup.
    source("token soup", &|stats| {
        run("token soup", 1000 * scale, 3, soup(), stats, |s| {
            check_all(s.as_bytes(), stats, &|| s.clone())
        })
    });
    // Random JSON trees of dyad fields.
    source("random trees", &|stats| {
        run(
            "random trees",
            1000 * scale,
            4,
            message_tree(),
            stats,
            |v| {
                let s = v.to_string();
                check_all(s.as_bytes(), stats, &|| s.clone())
            },
        )
    });
    // Mutations of the README examples: one mutation most of the time (so that a number
    // substitution lands in an otherwise valid message), up to four stacked otherwise.
    source("README mutations", &|stats| {
        let strategy = (
            0..examples.len(),
            prop_oneof![
                3 => mutation().prop_map(|m| vec![m]),
                1 => proptest::collection::vec(mutation(), 2..=4),
            ],
        );
        run(
            "README mutations",
            6000 * scale,
            5,
            strategy,
            stats,
            |(e, muts)| {
                let (t, body) = &examples[e];
                let mut doc = body.clone().into_bytes();
                let mut must_refuse = false;
                for m in &muts {
                    must_refuse = apply(&mut doc, m);
                }
                // Only a lone substitution is sure to land on a number of the message.
                must_refuse &= muts.len() == 1;
                let what = || {
                    format!(
                        "{t} example, {}: {}",
                        muts.iter()
                            .map(Mutation::describe)
                            .collect::<Vec<_>>()
                            .join(", "),
                        String::from_utf8_lossy(&doc)
                    )
                };
                let outcome = check_named(t, &doc, stats, &what)?;
                if must_refuse {
                    prop_assert!(outcome.is_err(), "accepted: {}", shorten(&what(), 4000));
                    stats.borrow_mut().must_refuse += 1;
                }
                Ok(())
            },
        )
    });
    sources
}

/// One kind of input of the suite and what it gave.
struct Source {
    name: &'static str,
    stats: Stats,
    wall: Duration,
}

/// Prints every source, then the totals; returns the totals.
fn report(sources: &[Source], wall: Duration) -> Stats {
    let mut total = Stats::default();
    println!(
        "{:<18} {:>9} {:>9} {:>9} {:>8} {:>14}",
        "input", "cases", "decodes", "accepted", "time s", "slowest µs"
    );
    for s in sources {
        let st = &s.stats;
        println!(
            "{:<18} {:>9} {:>9} {:>9} {:>8.2} {:>14.1}",
            s.name,
            st.cases,
            st.decodes,
            st.accepted,
            s.wall.as_secs_f64(),
            st.max.as_secs_f64() * 1e6
        );
        total.cases += st.cases;
        total.decodes += st.decodes;
        total.accepted += st.accepted;
        total.must_refuse += st.must_refuse;
        for (r, n) in &st.refused {
            *total.refused.entry(r).or_default() += n;
        }
        if st.max > total.max {
            total.max = st.max;
            total.max_what = format!("{}, {}", s.name, st.max_what);
        }
    }
    total.print("fuzz", wall);
    total
}

#[test]
fn fuzz_ten_thousand_cases() {
    let started = Instant::now();
    let sources = suite(1);
    let total = report(&sources, started.elapsed());
    assert_eq!(total.cases, 10_000);
}

#[test]
#[ignore = "10⁶ cases, about a minute in release: run with --ignored --nocapture"]
fn fuzz_a_million_cases() {
    let started = Instant::now();
    let sources = suite(100);
    let total = report(&sources, started.elapsed());
    assert_eq!(total.cases, 1_000_000);
}

// ---- targeted properties and regressions ----

/// Every README example is valid as printed (the base of the mutations).
#[test]
fn examples_are_valid_before_mutation() {
    for (t, body) in examples() {
        let stats = RefCell::new(Stats::default());
        let outcome = check_named(&t, body.as_bytes(), &stats, &|| body.clone()).unwrap();
        assert_eq!(outcome, Ok(()), "{t}: {body}");
    }
}

/// Deep nesting is refused by serde_json's recursion limit (128) as `malformed`, at the
/// top level and inside an event's free-form `data`, without exhausting the stack; a
/// document past the size limit is not parsed at all.
#[test]
fn deep_nesting_is_refused_without_overflow() {
    let stats = RefCell::new(Stats::default());
    for depth in [129, 1000, 10_000, 100_000, 300_000] {
        for doc in [
            "[".repeat(depth),
            format!("{}{}", "[".repeat(depth), "]".repeat(depth)),
            "{\"a\":".repeat(depth),
            format!(
                r#"{{"header":{{"schema":1,"sender":"c","stamp":1.0,"seq":0}},"kind":"info","message":"m","data":{}1{}}}"#,
                "[".repeat(depth),
                "]".repeat(depth)
            ),
        ] {
            for t in TYPES {
                let outcome =
                    check_named(t, doc.as_bytes(), &stats, &|| shorten(&doc, 80)).unwrap();
                let expected = if doc.len() > MAX_PAYLOAD_BYTES {
                    RejectReason::TooLarge
                } else {
                    RejectReason::Malformed
                };
                assert_eq!(
                    outcome,
                    Err(expected),
                    "{t}, depth {depth}: {}",
                    shorten(&doc, 80)
                );
            }
        }
    }
    // Just under the limit, nested data is a valid event (and round-trips).
    let depth = 120;
    let doc = format!(
        r#"{{"header":{{"schema":1,"sender":"c","stamp":1.0,"seq":0}},"kind":"info","message":"m","data":{}1.5{}}}"#,
        "[".repeat(depth),
        "]".repeat(depth)
    );
    let outcome = check_named("Event", doc.as_bytes(), &stats, &|| doc.clone()).unwrap();
    assert_eq!(outcome, Ok(()));
}

/// serde quotes a mistyped string whole in its message: a refusal's detail is cut to
/// `MAX_DETAIL` bytes, so that a 250 KB string does not travel on into logs and events.
#[test]
fn a_refusal_detail_is_bounded() {
    use dyad_proto::validate::MAX_DETAIL;
    for unit in ["x", "é", "\\n", "\\u00e9"] {
        let long = unit.repeat(240_000 / unit.len());
        let doc = format!(
            r#"{{"header":{{"schema":1,"sender":"c","stamp":1.0,"seq":"{long}"}},"kind":"info","message":"m"}}"#
        );
        let r = decode::<Event>(doc.as_bytes()).unwrap_err();
        assert_eq!(r.reason, RejectReason::Malformed, "{unit}");
        assert!(
            r.detail.len() <= MAX_DETAIL,
            "{unit}: {} bytes",
            r.detail.len()
        );
        assert!(r.detail.ends_with('…'), "{unit}: {}", r.detail);
        // A long text where an id belongs, and a long text where text belongs.
        let doc = format!(
            r#"{{"header":{{"schema":1,"sender":"{long}","stamp":1.0,"seq":0}},"kind":"info","message":"m"}}"#
        );
        let r = decode::<Event>(doc.as_bytes()).unwrap_err();
        assert_eq!(r.reason, RejectReason::BadId, "{unit}");
        assert!(r.detail.len() <= MAX_DETAIL);
        let doc = format!(
            r#"{{"header":{{"schema":1,"sender":"c","stamp":1.0,"seq":0}},"kind":"info","message":"{long}"}}"#
        );
        let r = decode::<Event>(doc.as_bytes()).unwrap_err();
        assert_eq!(r.reason, RejectReason::OutOfBounds, "{unit}");
        assert!(r.detail.len() <= MAX_DETAIL);
    }
}

/// When a body does not parse, `decode` still reports another schema as `schema`: the
/// probe reads only `header.schema`, and skips a mistyped value on the way rather than
/// quote it in a second serde error.
#[test]
fn the_schema_probe_reads_only_header_schema() {
    use RejectReason::*;
    let h = |schema: &str| {
        format!(r#"{{"header":{{"schema":{schema},"sender":"c","stamp":1.0,"seq":0}},"kind":"x"}}"#)
    };
    let long = "\\n".repeat(100_000);
    for (doc, reason) in [
        (h("2"), Schema),
        (h("1"), Malformed),
        (h("-2"), Malformed),
        (h("2.0"), Malformed),
        (h(&format!("\"{long}\"")), Malformed),
        (h("[[[[2]]]]"), Malformed),
        (format!("{} trailing", h("2")), Malformed),
        (format!(r#"{{"header":"{long}"}}"#), Malformed),
        (format!(r#""{long}""#), Malformed),
        (format!(r#"[{}]"#, h("2")), Malformed),
        // Two headers: no schema is read from either.
        (
            format!(r#"{{"header":{{"schema":2}},{}"#, &h("2")[1..]),
            Malformed,
        ),
    ] {
        let r = decode::<Event>(doc.as_bytes()).unwrap_err();
        assert_eq!(r.reason, reason, "{}: {r}", shorten(&doc, 100));
    }
}

/// A message that is wrong in a cheap way and also has a matrix that is not positive is
/// refused with the cheap reason: every cheap check runs before any eigenvalue.
#[test]
fn a_cheap_fault_is_reported_before_a_costly_one() {
    use RejectReason::*;
    // Symmetric and finite, but with a negative eigenvalue: passes every cheap check.
    let mut indefinite6 = common::diag6(500.0);
    indefinite6[2][2] = -5.0;
    let indefinite3 = serde_json::json!([[800, 0, 0], [0, -750, 0], [0, 0, 600]]);
    let indefinite6 = serde_json::to_value(indefinite6).unwrap();

    // (type, the matrix made indefinite, a message with it)
    type Costly = (&'static str, &'static str, Value);
    let mut costly: Vec<Costly> = Vec::new();
    let robot = serde_json::to_value(common::robot_state()).unwrap();
    let human = serde_json::to_value(common::human_state()).unwrap();
    for field in [
        "apparent_mass",
        "kp",
        "own_kp",
        "nominal_kp",
        "kd",
        "stiffness",
    ] {
        let mut v = robot.clone();
        v[field] = if field == "kd" {
            let mut m = common::diag6(40.0);
            m[0][0] = -40.0;
            serde_json::to_value(m).unwrap()
        } else {
            indefinite6.clone()
        };
        costly.push(("PartnerState", field, v));
    }
    let mut v = robot.clone();
    v["planned_ramps"][0]["target_kp"] = indefinite6.clone();
    costly.push(("PartnerState", "planned_ramps[0].target_kp", v));
    for field in ["stiffness_position", "nominal_stiffness_position"] {
        let mut v = human.clone();
        v[field] = indefinite3.clone();
        costly.push(("PartnerState", field, v));
    }
    let mut v = human.clone();
    v["stiffness"] = indefinite6.clone();
    costly.push(("PartnerState", "stiffness (human)", v));
    let mut v = serde_json::to_value(common::gain_command()).unwrap();
    v["kp"] = indefinite6.clone();
    costly.push(("GainCommand", "kp", v));
    let mut v = serde_json::to_value(common::partner_config()).unwrap();
    v["nominal_kp"] = indefinite6.clone();
    costly.push(("PartnerConfig", "nominal_kp", v));
    let mut v = serde_json::to_value(common::human_wrench()).unwrap();
    v["stiffness_truth"] = indefinite3.clone();
    costly.push(("HumanWrench", "stiffness_truth", v));

    // Cheap faults every message can carry, and some of each type.
    type Fault = (&'static str, RejectReason, fn(&mut Value));
    let header_faults: [Fault; 4] = [
        ("header.schema = 2", Schema, |v| {
            v["header"]["schema"] = 2.into()
        }),
        ("header.sender = a/b", BadId, |v| {
            v["header"]["sender"] = "a/b".into()
        }),
        ("header.stamp = -1", OutOfBounds, |v| {
            v["header"]["stamp"] = (-1.0).into()
        }),
        ("header.stamp = 1e13", OutOfBounds, |v| {
            v["header"]["stamp"] = 1e13.into()
        }),
    ];
    let own_faults = |t: &str| -> Vec<Fault> {
        match t {
            "PartnerState" => vec![
                ("controller with a control character", OutOfBounds, |v| {
                    v["controller"] = "a\u{1}b".into()
                }),
                ("grasp_point[2] = 1e13", OutOfBounds, |v| {
                    v["grasp_point"][2] = 1e13.into()
                }),
                ("base_rotation scaled", NotRotation, |v| {
                    v["base_rotation"] = serde_json::json!([[2, 0, 0], [0, 2, 0], [0, 0, 2]])
                }),
                ("envelope.kp_min[0] = 0", OutOfBounds, |v| {
                    v["envelope"] = serde_json::to_value(common::envelope()).unwrap();
                    v["envelope"]["kp_min"][0] = 0.into();
                }),
                ("65 planned ramps", Dimension, |v| {
                    let ramp =
                        serde_json::to_value(&common::robot_state().planned_ramps[0]).unwrap();
                    v["planned_ramps"] = Value::Array(vec![ramp; 65]);
                }),
            ],
            "GainCommand" => vec![
                ("ramp_duration = -0.5", OutOfBounds, |v| {
                    v["ramp_duration"] = (-0.5).into()
                }),
                ("target = ''", BadId, |v| v["target"] = "".into()),
                ("reason of 2000 bytes", OutOfBounds, |v| {
                    v["reason"] = "x".repeat(2000).into()
                }),
            ],
            "PartnerConfig" => vec![
                ("state_rate = 0", OutOfBounds, |v| {
                    v["state_rate"] = 0.into()
                }),
                ("dof = 33", Dimension, |v| v["dof"] = 33.into()),
                ("weight = -1", OutOfBounds, |v| v["weight"] = (-1).into()),
            ],
            "HumanWrench" => vec![
                ("human = *", BadId, |v| v["human"] = "*".into()),
                ("force[0] = 1e13", OutOfBounds, |v| {
                    v["force"][0] = 1e13.into()
                }),
            ],
            _ => vec![],
        }
    };

    let mut pairs = 0;
    for (t, field, msg) in &costly {
        // Alone, the indefinite matrix is refused as not positive.
        let bytes = msg.to_string().into_bytes();
        let stats = RefCell::new(Stats::default());
        let alone = check_named(t, &bytes, &stats, &|| String::new()).unwrap();
        assert_eq!(alone, Err(NotPositive), "{t} with {field} indefinite");
        for (fault, reason, f) in header_faults.iter().chain(own_faults(t).iter()) {
            let mut v = msg.clone();
            f(&mut v);
            let bytes = v.to_string().into_bytes();
            let got = check_named(t, &bytes, &stats, &|| String::new()).unwrap();
            assert_eq!(
                got,
                Err(*reason),
                "{t} with {field} indefinite and {fault}: the cheap reason must win"
            );
            pairs += 1;
        }
    }
    assert!(pairs >= 60, "{pairs} pairs");
}

/// A number replaced by one JSON cannot carry, or by one beyond ±1e12, in every number
/// of every README example: never accepted (exhaustive, not sampled).
#[test]
fn every_number_of_every_example_refuses_nan_infinity_and_1e13() {
    let stats = RefCell::new(Stats::default());
    let mut cases = 0;
    for (t, body) in examples() {
        let spans = number_spans(body.as_bytes());
        for span in spans {
            for with in [
                "NaN",
                "Infinity",
                "-Infinity",
                "1e999",
                "-1e999",
                "1e13",
                "-1e13",
            ] {
                let mut doc = body.clone().into_bytes();
                doc.splice(span.clone(), with.bytes());
                let outcome = check_named(&t, &doc, &stats, &|| {
                    String::from_utf8_lossy(&doc).into_owned()
                })
                .unwrap();
                assert!(
                    outcome.is_err(),
                    "{t}: {:?} replaced by {with} was accepted:\n{}",
                    &body[span.clone()],
                    String::from_utf8_lossy(&doc)
                );
                cases += 1;
            }
        }
    }
    assert!(cases > 1000, "{cases} cases");
}
