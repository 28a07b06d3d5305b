//! Generated inputs: JSON token soup, numbers JSON cannot carry, matrices, and random JSON
//! trees with dyad's field names.

use super::*;

/// Every field name of every message, for soup and random trees.
pub(super) const FIELDS: &[&str] = &[
    "header",
    "schema",
    "sender",
    "stamp",
    "seq",
    "kind",
    "controller",
    "base_rotation",
    "grasp_point",
    "grasp_rotation",
    "apparent_mass",
    "kp",
    "kd",
    "own_kp",
    "nominal_kp",
    "stiffness",
    "stiffness_position",
    "nominal_stiffness_position",
    "external_wrench",
    "pose_error",
    "applied_command",
    "epoch",
    "command_id",
    "envelope",
    "kp_min",
    "kp_max",
    "off_diagonal_max",
    "max_rate",
    "planned_ramps",
    "start",
    "duration",
    "target_kp",
    "reason",
    "target",
    "ramp_start",
    "ramp_duration",
    "model",
    "reference_point",
    "reference_wrench",
    "partners",
    "id",
    "alive",
    "stale",
    "last_stamp",
    "team_stiffness",
    "predicted_deviation",
    "polytope",
    "vertices",
    "volume",
    "extents",
    "max_norm",
    "compensation",
    "active",
    "weakened",
    "compensators",
    "remaining_deficit_norm",
    "bound_binds",
    "deviation_growth",
    "alarms",
    "partner",
    "message",
    "since",
    "data",
    "dof",
    "base_position",
    "state_rate",
    "compensates",
    "weight",
    "arm",
    "tick",
    "sim_time",
    "q",
    "v",
    "tau_ext",
    "tau",
    "human",
    "force",
    "stiffness_truth",
    "world",
    "state",
    "real_time_factor",
    "scenario",
    "reference_deviation",
    "reference_rotation",
    "rejected",
];

/// Strings that mean something somewhere: ids, enum values, reserved and bad names.
pub(super) const WORDS: &[&str] = &[
    "left",
    "right",
    "alice",
    "coordinator",
    "sim",
    "robot",
    "human",
    "full",
    "paper",
    "exact",
    "running",
    "finished",
    "info",
    "weakening",
    "partner_lost",
    "bound_binds",
    "malformed",
    "",
    "a/b",
    "*",
    "$",
    "é",
    "\u{0}",
    "\u{7f}",
    "line\nbreak",
];

pub(super) fn json_token() -> impl Strategy<Value = String> {
    prop_oneof![
        4 => prop::sample::select(vec![
            "{", "}", "[", "]", ",", ":", "null", "true", "false", "\"\"", " ", "\n", "0",
            "1", "-0", "0.5", "-1", "1e999", "-1e999", "1e13", "1e12", "NaN", "Infinity",
            "\"", "\\", "\"\\u0000\"", "\"\\ud800\"", "\"\\uD83D\\uDE00\"", "1.", ".5", "01",
            "1e", "--1", "+1", "0x10", "\u{feff}", "\u{0}", "é",
        ])
        .prop_map(str::to_string),
        4 => prop::sample::select(FIELDS).prop_map(|f| format!("\"{f}\":")),
        2 => prop::sample::select(WORDS).prop_map(|w| format!("{w:?}")),
        1 => any::<f64>().prop_map(|x| x.to_string()),
        1 => any::<i64>().prop_map(|x| x.to_string()),
        1 => any::<u64>().prop_map(|x| x.to_string()),
    ]
}

/// Tokens glued together, half of them after a valid header so that more of them get
/// past the header to the message's own fields.
pub(super) fn soup() -> impl Strategy<Value = String> {
    (
        any::<bool>(),
        proptest::collection::vec(json_token(), 0..96),
    )
        .prop_map(|(header, tokens)| {
            let mut s = String::new();
            if header {
                s.push_str(r#"{"header":{"schema":1,"sender":"left","stamp":1.0,"seq":0},"#);
            }
            for t in tokens {
                s.push_str(&t);
            }
            s
        })
}

/// Interesting numbers, finite (a `Value` cannot hold others).
pub(super) fn number() -> impl Strategy<Value = Value> {
    prop_oneof![
        prop::sample::select(vec![
            0.0,
            -0.0,
            1.0,
            -1.0,
            0.5,
            500.0,
            1e12,
            -1e12,
            1e12 + 1.0,
            1e13,
            1e-300,
            5e-324,
            f64::MAX,
            f64::MIN_POSITIVE,
            1767225600000.0,
        ])
        .prop_map(Value::from),
        (-1e3..1e3f64).prop_map(Value::from),
        any::<f64>().prop_filter_map("finite", |x| serde_json::Number::from_f64(x)
            .map(Value::Number)),
        any::<u64>().prop_map(Value::from),
        any::<i64>().prop_map(Value::from),
    ]
}

/// A 3×3 or 6×6 matrix of one of the kinds the checks care about, at some scale.
pub(super) fn matrix() -> impl Strategy<Value = Value> {
    (
        prop::sample::select(vec![3usize, 6]),
        0u8..6,
        prop::sample::select(vec![1.0, 1e-3, 1e3, 1e6, 1e11, 1e12, 1e-300]),
        proptest::collection::vec(-1.0..1.0f64, 36),
    )
        .prop_map(|(n, kind, scale, r)| {
            let a = |i: usize, j: usize| r[i * n + j];
            let m: Vec<Vec<f64>> = (0..n)
                .map(|i| {
                    (0..n)
                        .map(|j| {
                            let x = match kind {
                                // Random.
                                0 => a(i, j),
                                // Symmetric, indefinite in general.
                                1 => a(i, j) + a(j, i),
                                // Symmetric positive definite: AᵀA + I/10.
                                2 => {
                                    (0..n).map(|k| a(k, i) * a(k, j)).sum::<f64>()
                                        + if i == j { 0.1 } else { 0.0 }
                                }
                                // Diagonally dominant, non-symmetric: positive real parts.
                                3 => {
                                    if i == j {
                                        n as f64 + a(i, i).abs()
                                    } else {
                                        a(i, j)
                                    }
                                }
                                // Rank one.
                                4 => a(0, i) * a(0, j),
                                // Nearly a rotation (identity plus noise).
                                _ => f64::from(u8::from(i == j)) + 1e-7 * a(i, j),
                            };
                            if kind == 5 { x } else { x * scale }
                        })
                        .collect()
                })
                .collect();
            serde_json::to_value(m).unwrap_or(Value::Null)
        })
}

pub(super) fn leaf() -> impl Strategy<Value = Value> {
    prop_oneof![
        Just(Value::Null),
        any::<bool>().prop_map(Value::Bool),
        number(),
        prop::sample::select(WORDS).prop_map(|w| Value::String(w.to_string())),
        "\\PC{0,24}".prop_map(Value::String),
        matrix(),
        proptest::collection::vec(number(), 0..8).prop_map(Value::Array),
    ]
}

pub(super) fn key() -> impl Strategy<Value = String> {
    prop_oneof![
        8 => prop::sample::select(FIELDS).prop_map(str::to_string),
        1 => "\\PC{0,8}",
    ]
}

pub(super) fn tree() -> impl Strategy<Value = Value> {
    leaf().prop_recursive(4, 48, 8, |inner| {
        prop_oneof![
            proptest::collection::vec(inner.clone(), 0..8).prop_map(Value::Array),
            proptest::collection::vec((key(), inner), 0..8)
                .prop_map(|kv| Value::Object(kv.into_iter().collect())),
        ]
    })
}

/// A random object of dyad fields, with a valid header half of the time.
pub(super) fn message_tree() -> impl Strategy<Value = Value> {
    (
        any::<bool>(),
        proptest::collection::vec((key(), tree()), 0..12),
    )
        .prop_map(|(header, kv)| {
            let mut m: serde_json::Map<String, Value> = kv.into_iter().collect();
            if header {
                m.insert(
                    "header".into(),
                    serde_json::json!({"schema": 1, "sender": "left", "stamp": 1.0, "seq": 0}),
                );
            }
            Value::Object(m)
        })
}
