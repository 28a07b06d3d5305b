//! dyad's wire contract: key expressions, JSON messages with a schema version, and the
//! validation every receiver applies before using one (DESIGN §8).
//!
//! No transport here: the bus crate carries these bytes over Zenoh, and a Python or C
//! client can speak dyad from `README.md` alone. Everything a receiver gets from outside
//! goes through [`decode`]: parse, then [`Validate`]; a refused message carries a
//! [`RejectReason`] with a stable name for counters and logs.

pub mod keys;
pub mod messages;
pub mod validate;

use serde::de::DeserializeOwned;

pub use keys::{Id, Topic};
pub use messages::*;
pub use validate::{
    CommandGate, FUTURE_TOLERANCE_S, MAX_MAGNITUDE, RejectCounters, RejectReason, Rejection,
    Validate, check_fresh, check_fresh_with, check_sender, check_target,
};

/// Largest payload [`decode`] parses (bytes). The largest dyad message (a team status with
/// a 64-vertex polytope) is ~20 kB; anything far larger is an error or an attack.
pub const MAX_PAYLOAD_BYTES: usize = 256 * 1024;

/// Parses and validates one message. Parse errors are `malformed` with serde's message,
/// except: a literal beyond f64 (`1e999`, JSON's only way to say ∞) is `non_finite`; a
/// fixed-size vector or matrix of the wrong length is `dimension`; a message of another
/// schema is `schema` even when its body would not parse.
pub fn decode<T: DeserializeOwned + Validate>(bytes: &[u8]) -> Result<T, Rejection> {
    if bytes.len() > MAX_PAYLOAD_BYTES {
        return Err(Rejection::new(
            RejectReason::TooLarge,
            format!(
                "payload of {} bytes (at most {MAX_PAYLOAD_BYTES})",
                bytes.len()
            ),
        ));
    }
    match serde_json::from_slice::<T>(bytes) {
        Ok(msg) => {
            msg.validate()?;
            Ok(msg)
        }
        Err(e) => {
            if let Some(schema) = probe_schema(bytes)
                && schema != u64::from(SCHEMA_VERSION)
            {
                return Err(Rejection::new(
                    RejectReason::Schema,
                    format!("schema {schema} (this is {SCHEMA_VERSION})"),
                ));
            }
            let detail = e.to_string();
            let reason = if detail.starts_with("number out of range") {
                RejectReason::NonFinite
            } else if detail.starts_with("invalid length")
                || (detail.starts_with("trailing characters") && is_json(bytes))
            {
                // A fixed-size vector or matrix with too few entries ("invalid length") or
                // too many (serde stops after N and finds more: "trailing characters" in
                // a document that is itself valid JSON).
                RejectReason::Dimension
            } else {
                RejectReason::Malformed
            };
            Err(Rejection::new(reason, detail))
        }
    }
}

fn is_json(bytes: &[u8]) -> bool {
    serde_json::from_slice::<serde::de::IgnoredAny>(bytes).is_ok()
}

/// `header.schema` of a document that may not parse as any message of this schema.
fn probe_schema(bytes: &[u8]) -> Option<u64> {
    #[derive(serde::Deserialize)]
    struct Probe {
        header: ProbeHeader,
    }
    #[derive(serde::Deserialize)]
    struct ProbeHeader {
        schema: u64,
    }
    serde_json::from_slice::<Probe>(bytes)
        .ok()
        .map(|p| p.header.schema)
}

/// Serialises a message to JSON bytes.
///
/// Cannot fail for dyad messages (structs, enums and string-keyed JSON values only). A
/// NaN would be written as `null`, which every receiver refuses: validate before sending
/// (the bus does).
pub fn encode<T: Message>(msg: &T) -> Vec<u8> {
    serde_json::to_vec(msg).unwrap_or_default()
}

/// [`encode`] for any serialisable value, with the error.
pub fn try_encode<T: serde::Serialize>(msg: &T) -> Result<Vec<u8>, serde_json::Error> {
    serde_json::to_vec(msg)
}
