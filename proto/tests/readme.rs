//! The README's examples are part of the contract: every ```json block must carry a marker
//! and behave as it says, so the documentation cannot rot.
//!
//! `<!-- example: T -->` before a block: it decodes and validates as `T` (unknown fields
//! are refused, so every field shown is a real one). `<!-- reject: reason T -->`: decoding it as `T` fails
//! with that reason.

use dyad_proto::*;

mod common;

use common::{Expect, README, readme_blocks as blocks};

fn check<T: Message>(line: usize, expect: &Expect, body: &str) -> Option<RejectReason> {
    match (decode::<T>(body.as_bytes()), expect) {
        (Ok(_), Expect::Valid(_)) => None,
        (Err(r), Expect::Valid(_)) => panic!("README line {line}: {} refused: {r}", T::NAME),
        (Ok(_), Expect::Reject(reason, _)) => {
            panic!("README line {line}: accepted, the README says it is refused ({reason})")
        }
        (Err(r), Expect::Reject(reason, _)) => {
            assert_eq!(
                r.reason.as_str(),
                reason,
                "README line {line}: refused for another reason: {r}"
            );
            Some(r.reason)
        }
    }
}

#[test]
fn readme_examples_parse_and_validate() {
    let blocks = blocks();
    let mut types = std::collections::BTreeSet::new();
    let mut reasons = 0;
    for (line, expect, body) in &blocks {
        let t = match expect {
            Expect::Valid(t) | Expect::Reject(_, t) => t.as_str(),
        };
        let r = match t {
            "PartnerState" => check::<PartnerState>(*line, expect, body),
            "GainCommand" => check::<GainCommand>(*line, expect, body),
            "TeamStatus" => check::<TeamStatus>(*line, expect, body),
            "TeamClock" => check::<TeamClock>(*line, expect, body),
            "Event" => check::<Event>(*line, expect, body),
            "PartnerConfig" => check::<PartnerConfig>(*line, expect, body),
            "JointState" => check::<JointState>(*line, expect, body),
            "HumanWrench" => check::<HumanWrench>(*line, expect, body),
            "SimStatus" => check::<SimStatus>(*line, expect, body),
            other => panic!("README line {line}: unknown message type {other:?}"),
        };
        if matches!(expect, Expect::Valid(_)) {
            types.insert(t.to_string());
        }
        reasons += usize::from(r.is_some());
    }
    // Every message type has at least one valid example.
    assert_eq!(types.len(), 9, "examples for {types:?}");
    assert!(reasons >= 8, "only {reasons} rejection examples");
}

#[test]
fn readme_lists_every_reason_and_key() {
    for r in RejectReason::ALL {
        assert!(
            README.contains(&format!("| `{}` |", r.as_str())),
            "README does not list rejection reason {r}"
        );
    }
    for key in [
        "dyad/<team>/partner/<id>/state",
        "dyad/<team>/partner/<id>/gains",
        "dyad/<team>/team",
        "dyad/<team>/events",
        "dyad/<team>/alive/<id>",
        "dyad/<team>/query/team",
        "dyad/<team>/query/partner/<id>/config",
        "dyad/sim/<world>/arm/<id>/joint_state",
        "dyad/sim/<world>/human/<id>/wrench",
        "dyad/sim/<world>/status",
    ] {
        assert!(README.contains(&format!("`{key}`")), "README lacks {key}");
        // The documented shape is the one the code builds.
        let concrete = key
            .replace("<team>", "t")
            .replace("<world>", "w")
            .replace("<id>", "x");
        Topic::parse(&concrete).unwrap_or_else(|e| panic!("{key}: {e}"));
    }
}
