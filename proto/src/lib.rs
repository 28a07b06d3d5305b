//! dyad's wire contract: key expressions, JSON messages with a schema version, and the
//! validation every receiver applies before using one (docs/architecture.md §Proto).
//!
//! No transport here: the bus crate carries these bytes over Zenoh, and a Python or C
//! client can speak dyad from `README.md` alone. Everything a receiver gets from outside
//! goes through [`decode`]: parse, then [`Validate`]; a refused message carries a
//! [`RejectReason`] with a stable name for counters and logs.

pub mod convert;
pub mod keys;
pub mod messages;
mod reject;
pub mod validate;

use serde::de::DeserializeOwned;

pub use convert::{FromWire, ToWire};
pub use keys::{Id, Topic};
pub use messages::*;
pub use validate::{
    CommandGate, FUTURE_TOLERANCE_S, MAX_MAGNITUDE, RejectCounters, RejectReason, RejectTally,
    Rejection, Validate, check_fresh, check_fresh_with, check_sender, check_target,
};

/// Largest payload [`decode`] parses (bytes). The largest dyad message (a team status with
/// a 64-vertex polytope) is ~20 kB; anything far larger is an error or an attack.
pub const MAX_PAYLOAD_BYTES: usize = 256 * 1024;

/// Parses and validates one message. Parse errors are `malformed` with serde's message,
/// except: a literal beyond f64 (`1e999`, JSON's only way to say ∞) is `non_finite`; a
/// fixed-size vector or matrix of the wrong length is `dimension`; a message of another
/// schema is `schema` even when its body would not parse.
///
/// The checks run cheapest first, so that what a refusal costs is bounded by the cheapest
/// fault of the message: the size (no parsing beyond [`MAX_PAYLOAD_BYTES`]), then the JSON
/// shape (serde, linear in the size, nesting bounded by serde_json's recursion limit),
/// then every cheap check of the whole message ([`Validate::validate_cheap`]), and only
/// when all of them passed the eigenvalue checks ([`Validate::validate_costly`]).
///
/// A gain command as an agent receives it, then the same command with a K_Px that no
/// spring has (an eigenvalue with a negative real part):
///
/// ```
/// use dyad_proto::{GainCommand, Header, Id, RejectReason, decode, encode};
///
/// let coordinator = Id::new("coordinator").unwrap();
/// let mut kp = [[0.0; 6]; 6];
/// for (i, row) in kp.iter_mut().enumerate() {
///     row[i] = 500.0; // 1/s², the agent's base axes
/// }
/// let command = GainCommand {
///     header: Header::new(&coordinator, 2.0, 0),
///     target: "left".into(),
///     command_id: 1,
///     epoch: 1,
///     kp,
///     ramp_start: 2.0,
///     ramp_duration: 0.02,
///     ramp_shape: Default::default(),
///     reason: "compensate right".into(),
/// };
/// let received: GainCommand = decode(&encode(&command)).unwrap();
/// assert_eq!(received, command);
///
/// let mut unstable = command.clone();
/// unstable.kp[2][2] = -500.0;
/// let refused = decode::<GainCommand>(&encode(&unstable)).unwrap_err();
/// assert_eq!(refused.reason, RejectReason::NotPositive);
/// ```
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
            msg.validate_cheap()?;
            msg.validate_costly()?;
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
///
/// Reads only the path to `header.schema`, skipping the other members (`IgnoredAny`, which
/// still checks the JSON syntax of the whole document). Anything else on that path ends
/// the probe at once with a fixed error: no second serde message quoting a mistyped value
/// (a 200 kB string formatted once more), no walk through an array of arrays.
fn probe_schema(bytes: &[u8]) -> Option<u64> {
    use serde::de::{DeserializeSeed, Deserializer, Error, IgnoredAny, MapAccess, SeqAccess};
    use std::fmt;

    /// Visits the document (0), its `header` (1) or `header.schema` (2).
    struct Probe(u8);

    fn absent<E: Error>() -> E {
        E::custom("no integer header.schema")
    }

    impl<'de> DeserializeSeed<'de> for Probe {
        type Value = Option<u64>;
        fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Option<u64>, D::Error> {
            d.deserialize_any(self)
        }
    }

    impl<'de> serde::de::Visitor<'de> for Probe {
        type Value = Option<u64>;
        fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
            f.write_str("any JSON value")
        }
        fn visit_u64<E: Error>(self, v: u64) -> Result<Option<u64>, E> {
            if self.0 == 2 {
                Ok(Some(v))
            } else {
                Err(absent())
            }
        }
        fn visit_bool<E: Error>(self, _: bool) -> Result<Option<u64>, E> {
            Err(absent())
        }
        fn visit_i64<E: Error>(self, _: i64) -> Result<Option<u64>, E> {
            Err(absent())
        }
        fn visit_f64<E: Error>(self, _: f64) -> Result<Option<u64>, E> {
            Err(absent())
        }
        fn visit_str<E: Error>(self, _: &str) -> Result<Option<u64>, E> {
            Err(absent())
        }
        fn visit_unit<E: Error>(self) -> Result<Option<u64>, E> {
            Err(absent())
        }
        fn visit_seq<A: SeqAccess<'de>>(self, _: A) -> Result<Option<u64>, A::Error> {
            Err(absent())
        }
        fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Option<u64>, A::Error> {
            let want = match self.0 {
                0 => "header",
                1 => "schema",
                _ => return Err(absent()),
            };
            let mut found = None;
            while let Some(key) = map.next_key::<std::borrow::Cow<'_, str>>()? {
                if key != want {
                    map.next_value::<IgnoredAny>()?;
                } else if found.is_none() {
                    found = Some(map.next_value_seed(Probe(self.0 + 1))?);
                } else {
                    // A duplicate: which one would count is anyone's guess.
                    return Err(absent());
                }
            }
            Ok(found.flatten())
        }
    }

    let mut de = serde_json::Deserializer::from_slice(bytes);
    let schema = Probe(0).deserialize(&mut de).ok()?;
    de.end().ok()?;
    schema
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
