//! The messages, as serde types. JSON field names are the Rust names; matrices are arrays
//! of rows (`m[row][col]`), vectors arrays; twists and small displacements `[v; ω]`,
//! wrenches `[f; m]`, linear part first. SI units: m, rad, s, kg, N, N·m.
//!
//! Unknown fields are refused (`malformed`): a misspelt optional field would otherwise
//! vanish silently. Optional fields may be absent or `null`.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize, de::DeserializeOwned};

use crate::keys::{Id, Topic};
use crate::validate::{
    MAX_ITEMS, MAX_JOINTS, Pass, Positivity, RejectReason, RejectTally, Rejection, Validate,
    check_sender, count, finite, finite_matrix, finite_slice, id, json_numbers, non_negative,
    rotation, tally, text,
};

/// `Message` for each listed type: its name and the id its key must carry; each area's
/// file lists its own messages.
macro_rules! message {
    ($($t:ident: |$m:ident| $key_id:expr;)*) => {$(
        impl Message for $t {
            const NAME: &'static str = stringify!($t);
            fn header(&self) -> &Header {
                &self.header
            }
            fn key_id(&self) -> Option<&str> {
                let $m = self;
                $key_id
            }
        }
    )*};
}

mod partner;
mod sim;
mod team;

pub use partner::*;
pub use sim::*;
pub use team::*;

/// Version of this wire contract. A message with another `header.schema` is refused.
pub const SCHEMA_VERSION: u32 = 1;

/// A 3-vector (m, N, … as the field says).
pub type Vec3 = [f64; 3];
/// A 6-vector, linear part first: `[v; ω]`, `[δp; δθ]` or `[f; m]`.
pub type Vec6 = [f64; 6];
/// A 3×3 matrix as rows.
pub type Mat3 = [[f64; 3]; 3];
/// A 6×6 matrix as rows, blocks ordered linear then angular.
pub type Mat6 = [[f64; 6]; 6];

/// Every dyad message: a JSON type that validates itself and carries a [`Header`].
pub trait Message: Serialize + DeserializeOwned + Validate + Send + Sync + 'static {
    /// The type's name, as in the README (for logs).
    const NAME: &'static str;
    fn header(&self) -> &Header;
    /// The id this message claims the `<id>` (or `<world>`) of its key is: the sender of
    /// a state or config, the target of a gain command, the arm, human or world of
    /// simulator messages; `None` for team-wide messages.
    fn key_id(&self) -> Option<&str>;
}

/// Opens every message.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Header {
    /// Wire-contract version, [`SCHEMA_VERSION`].
    pub schema: u32,
    /// Id of the sending service (agent, human service, coordinator, simulator).
    pub sender: String,
    /// When the message was made, on the sender's clock (s): the simulator's time when
    /// the system is simulated (every service then follows `SimStatus.sim_time`),
    /// otherwise UNIX time. Freshness checks compare it with the receiver's same clock.
    pub stamp: f64,
    /// Counts the sender's messages on one key: 0, 1, 2, … A gap means lost messages; a
    /// drop back to 0 means the sender restarted.
    pub seq: u64,
}

impl Header {
    pub fn new(sender: &Id, stamp: f64, seq: u64) -> Header {
        Header {
            schema: SCHEMA_VERSION,
            sender: sender.to_string(),
            stamp,
            seq,
        }
    }
}

impl Validate for Header {
    fn validate_cheap(&self) -> Result<(), Rejection> {
        if self.schema != SCHEMA_VERSION {
            return Err(Rejection::new(
                RejectReason::Schema,
                format!("schema {} (this is {SCHEMA_VERSION})", self.schema),
            ));
        }
        id("header.sender", &self.sender)?;
        non_negative("header.stamp", self.stamp)
    }
}

/// Numbers the headers of one stream of messages (one key) for one sender.
#[derive(Clone, Debug)]
pub struct HeaderSource {
    sender: Id,
    next_seq: u64,
}

impl HeaderSource {
    pub fn new(sender: Id) -> HeaderSource {
        HeaderSource {
            sender,
            next_seq: 0,
        }
    }

    /// The next header, stamped `stamp` (s, sender's clock).
    pub fn next(&mut self, stamp: f64) -> Header {
        let h = Header::new(&self.sender, stamp, self.next_seq);
        self.next_seq = self.next_seq.wrapping_add(1);
        h
    }

    pub fn sender(&self) -> &Id {
        &self.sender
    }
}

/// Seconds since the UNIX epoch: the `stamp` clock of services that are not simulated.
pub fn unix_now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

/// A fresh coordinator epoch: UNIX time in ms, so a restarted coordinator's commands
/// supersede those of its predecessor.
pub fn new_epoch() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}

/// What kind of partner holds the load.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum PartnerKind {
    Robot,
    Human,
}

/// `wrong_sender` unless the id a message names for itself ([`Message::key_id`]) is the one
/// in `key`; `malformed` or `bad_id` if `key` is not a dyad key. Stops a partner from
/// speaking for another, and catches messages published on the wrong key.
pub fn check_key<T: Message>(key: &str, msg: &T) -> Result<(), Rejection> {
    let topic = Topic::parse(key)?;
    let key_id = match &topic {
        Topic::SimStatus { world } => Some(world),
        t => t.id(),
    };
    match (key_id, msg.key_id()) {
        (Some(k), Some(m)) => check_sender(k.as_str(), m),
        _ => Ok(()),
    }
}
