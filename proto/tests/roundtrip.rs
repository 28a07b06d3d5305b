//! Every message survives encode → decode unchanged and validates.

mod common;

use common::*;
use dyad_proto::*;

fn round_trip<T: Message + PartialEq + std::fmt::Debug>(msg: T) {
    msg.validate()
        .unwrap_or_else(|e| panic!("{} fixture invalid: {e}", T::NAME));
    let bytes = encode(&msg);
    let back: T = decode(&bytes).unwrap_or_else(|e| {
        panic!(
            "{} did not decode: {e}\n{}",
            T::NAME,
            String::from_utf8_lossy(&bytes)
        )
    });
    assert_eq!(back, msg, "{}", T::NAME);
    assert_eq!(back.header().schema, SCHEMA_VERSION);
}

#[test]
fn every_message_round_trips() {
    round_trip(robot_state());
    round_trip(human_state());
    round_trip(gain_command());
    round_trip(team_status());
    round_trip(event());
    round_trip(partner_config());
    round_trip(joint_state());
    round_trip(human_wrench());
    round_trip(sim_status());
}

#[test]
fn optional_fields_are_left_out_and_may_be_null() {
    let json = String::from_utf8(encode(&human_state())).unwrap();
    assert!(!json.contains("apparent_mass"), "{json}");
    assert!(!json.contains("planned_ramps"), "{json}");
    // A client that writes null for an absent optional field is understood.
    let mut v: serde_json::Value = serde_json::from_str(&json).unwrap();
    v["apparent_mass"] = serde_json::Value::Null;
    v["kp"] = serde_json::Value::Null;
    let back: PartnerState = decode(v.to_string().as_bytes()).unwrap();
    assert_eq!(back, human_state());
}

#[test]
fn floats_survive_exactly() {
    // Shortest round-trip printing: what a sender computed is what a receiver gets.
    let mut s = robot_state();
    s.grasp_point = [0.1 + 0.2, 1.0 / 3.0, std::f64::consts::PI * 1e-7];
    let back: PartnerState = decode(&encode(&s)).unwrap();
    assert_eq!(back.grasp_point, s.grasp_point);
}

#[test]
fn header_source_numbers_messages() {
    let mut src = HeaderSource::new(id("left"));
    let a = src.next(1.0);
    let b = src.next(1.01);
    assert_eq!((a.seq, b.seq), (0, 1));
    assert_eq!(a.sender, "left");
    assert_eq!(b.stamp, 1.01);
    assert_eq!(a.schema, SCHEMA_VERSION);
}
