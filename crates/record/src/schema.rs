//! Which wire type each key carries, and its JSON Schema (generated from the proto types
//! with `schemars`, every subschema inlined so a viewer needs no `$ref` resolution).

use dyad_proto::keys::Topic;
use dyad_proto::messages::{
    Event, GainCommand, HumanWrench, JointState, PartnerState, SimStatus, TeamClock, TeamStatus,
};
use schemars::JsonSchema;
use schemars::generate::SchemaSettings;

/// The MCAP schema encoding of every schema a recording holds.
pub const SCHEMA_ENCODING: &str = "jsonschema";
/// The MCAP message encoding of every channel: the JSON payload as it was on the wire.
pub const MESSAGE_ENCODING: &str = "json";

/// The wire type of a key's messages, by its name in the README (`PartnerState`, …);
/// `None` for keys that carry no typed message (or no dyad key at all).
pub fn type_of(key: &str) -> Option<&'static str> {
    Some(match Topic::parse(key).ok()? {
        Topic::PartnerState { .. } => "PartnerState",
        Topic::PartnerGains { .. } => "GainCommand",
        Topic::Team { .. } => "TeamStatus",
        Topic::Clock { .. } => "TeamClock",
        Topic::Events { .. } => "Event",
        Topic::JointState { .. } => "JointState",
        Topic::HumanWrench { .. } => "HumanWrench",
        Topic::SimStatus { .. } => "SimStatus",
        Topic::Alive { .. }
        | Topic::QueryTeam { .. }
        | Topic::QueryPartnerConfig { .. }
        | Topic::SimAlive { .. } => return None,
    })
}

/// The JSON Schema (draft 2020-12, as a JSON document) of a wire type named as
/// [`type_of`] names it.
pub fn schema_of(name: &str) -> Option<serde_json::Value> {
    Some(match name {
        "PartnerState" => generate::<PartnerState>(),
        "GainCommand" => generate::<GainCommand>(),
        "TeamStatus" => generate::<TeamStatus>(),
        "TeamClock" => generate::<TeamClock>(),
        "Event" => generate::<Event>(),
        "JointState" => generate::<JointState>(),
        "HumanWrench" => generate::<HumanWrench>(),
        "SimStatus" => generate::<SimStatus>(),
        _ => return None,
    })
}

/// The schema of `T` as a receiver reads it (fields with a default are optional).
pub fn generate<T: JsonSchema>() -> serde_json::Value {
    SchemaSettings::draft2020_12()
        .with(|s| s.inline_subschemas = true)
        .for_deserialize()
        .into_generator()
        .into_root_schema_for::<T>()
        .to_value()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_message_key_has_a_schema_with_its_fields() {
        for (key, name) in [
            ("dyad/t/partner/left/state", "PartnerState"),
            ("dyad/t/partner/left/gains", "GainCommand"),
            ("dyad/t/team", "TeamStatus"),
            ("dyad/t/events", "Event"),
            ("dyad/sim/w/arm/left/joint_state", "JointState"),
            ("dyad/sim/w/human/h/wrench", "HumanWrench"),
            ("dyad/sim/w/status", "SimStatus"),
        ] {
            assert_eq!(type_of(key), Some(name), "{key}");
            let schema = schema_of(name).unwrap();
            assert_eq!(schema["type"], "object", "{name}");
            assert_eq!(schema["additionalProperties"], false, "{name}");
            let required = schema["required"].as_array().unwrap();
            assert!(required.iter().any(|r| r == "header"), "{name}");
            // Inlined: no reference left to resolve.
            assert!(!schema.to_string().contains("$ref"), "{name}");
        }
        for key in ["dyad/t/alive/left", "dyad/t/query/team", "other/key"] {
            assert_eq!(type_of(key), None, "{key}");
        }
        assert!(schema_of("Nope").is_none());
    }

    #[test]
    fn matrices_are_nested_arrays_and_optional_fields_optional() {
        let s = schema_of("PartnerState").unwrap();
        let kp = &s["properties"]["kp"];
        assert!(kp.to_string().contains("\"array\""), "{kp}");
        let required: Vec<&str> = s["required"]
            .as_array()
            .unwrap()
            .iter()
            .filter_map(|r| r.as_str())
            .collect();
        assert!(required.contains(&"stiffness"));
        assert!(!required.contains(&"kp"));
        let stiffness = &s["properties"]["stiffness"];
        assert_eq!(stiffness["type"], "array");
        assert_eq!(stiffness["minItems"], 6);
        assert_eq!(stiffness["items"]["type"], "array");
    }
}
