//! Typed publishing: every message is validated before it leaves, and goes out as
//! `application/json` with the QoS its topic calls for (proto/README.md, key table).

use std::marker::PhantomData;
use std::time::{Duration, Instant};

use dyad_proto::{Message, Topic};
use zenoh::bytes::Encoding;
use zenoh::qos::{CongestionControl, Priority};

use crate::BusError;

/// Delivery classes of dyad's topics.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Qos {
    /// Periodic state where the latest wins (partner states): drop under congestion,
    /// priority data_high.
    State,
    /// Periodic status (team, simulator): drop under congestion, priority data.
    Status,
    /// Commands that must arrive (gain commands): block, interactive_high, express.
    Command,
    /// Events that must arrive: block, priority data.
    Event,
    /// What a simulator tells observers of its arms and hands (joint-state telemetry, the
    /// hand's force): drop under congestion, priority data_low — no reader may hold up the
    /// simulator (the arms' control itself is on their point-to-point robot links).
    Telemetry,
}

impl Qos {
    /// The class the README assigns to a key.
    pub fn for_topic(topic: &Topic) -> Qos {
        match topic {
            // The clock paces a lock-step world: as fresh as the states it follows.
            Topic::PartnerState { .. } | Topic::Clock { .. } => Qos::State,
            Topic::PartnerGains { .. } => Qos::Command,
            Topic::Team { .. } | Topic::SimStatus { .. } => Qos::Status,
            Topic::Events { .. } => Qos::Event,
            Topic::JointState { .. } | Topic::HumanWrench { .. } => Qos::Telemetry,
            Topic::Alive { .. }
            | Topic::SimAlive { .. }
            | Topic::QueryTeam { .. }
            | Topic::QueryPartnerConfig { .. } => Qos::Status,
        }
    }

    /// [`Qos::for_topic`] of a key; [`Qos::State`] if it is not a dyad key.
    pub fn for_key(key: &str) -> Qos {
        Topic::parse(key)
            .map(|t| Qos::for_topic(&t))
            .unwrap_or(Qos::State)
    }

    pub fn congestion_control(self) -> CongestionControl {
        match self {
            Qos::State | Qos::Status | Qos::Telemetry => CongestionControl::Drop,
            Qos::Command | Qos::Event => CongestionControl::Block,
        }
    }

    pub fn priority(self) -> Priority {
        match self {
            Qos::State => Priority::DataHigh,
            Qos::Status | Qos::Event => Priority::Data,
            Qos::Command => Priority::InteractiveHigh,
            Qos::Telemetry => Priority::DataLow,
        }
    }

    pub fn express(self) -> bool {
        matches!(self, Qos::Command)
    }
}

fn payload<T: Message>(key: &str, msg: &T) -> Result<Vec<u8>, BusError> {
    msg.validate().map_err(|rejection| BusError::Invalid {
        key: key.to_string(),
        message: T::NAME,
        rejection,
    })?;
    dyad_proto::try_encode(msg).map_err(|source| BusError::Encode {
        key: key.to_string(),
        source,
    })
}

/// A put of `msg` on `key` (validated and encoded first) with the QoS of its topic, ready
/// to be awaited or waited on.
fn json_put<'a, T: Message>(
    session: &'a zenoh::Session,
    key: &'a str,
    msg: &T,
) -> Result<
    zenoh::pubsub::PublicationBuilder<
        zenoh::pubsub::PublisherBuilder<'a, 'a>,
        zenoh::pubsub::PublicationBuilderPut,
    >,
    BusError,
> {
    let bytes = payload(key, msg)?;
    let qos = Qos::for_key(key);
    Ok(session
        .put(key, bytes)
        .encoding(Encoding::APPLICATION_JSON)
        .congestion_control(qos.congestion_control())
        .priority(qos.priority())
        .express(qos.express()))
}

fn put_error(key: &str) -> impl FnOnce(zenoh::Error) -> BusError + '_ {
    move |source| BusError::Put {
        key: key.to_string(),
        source,
    }
}

/// Publishes one message on `key` with the QoS of its topic. For a stream of messages on
/// one key, [`JsonPublisher`] saves the per-message declaration.
pub async fn put_json<T: Message>(
    session: &zenoh::Session,
    key: &str,
    msg: &T,
) -> Result<(), BusError> {
    json_put(session, key, msg)?.await.map_err(put_error(key))
}

/// [`put_json`] from a thread outside the async runtime (a watchdog's): blocks until sent.
pub fn put_json_wait<T: Message>(
    session: &zenoh::Session,
    key: &str,
    msg: &T,
) -> Result<(), BusError> {
    zenoh::Wait::wait(json_put(session, key, msg)?).map_err(put_error(key))
}

/// A long-lived publisher of one message type on one key.
pub struct JsonPublisher<T> {
    publisher: zenoh::pubsub::Publisher<'static>,
    key: String,
    _message: PhantomData<fn(&T)>,
}

impl<T: Message> JsonPublisher<T> {
    /// Declares a publisher on `key` with the QoS of its topic.
    pub async fn declare(
        session: &zenoh::Session,
        key: impl Into<String>,
    ) -> Result<JsonPublisher<T>, BusError> {
        let key = key.into();
        let qos = Qos::for_key(&key);
        JsonPublisher::declare_with(session, key, qos).await
    }

    /// Declares a publisher on `key` with an explicit QoS class.
    pub async fn declare_with(
        session: &zenoh::Session,
        key: impl Into<String>,
        qos: Qos,
    ) -> Result<JsonPublisher<T>, BusError> {
        let key = key.into();
        let publisher = session
            .declare_publisher(key.clone())
            .encoding(Encoding::APPLICATION_JSON)
            .congestion_control(qos.congestion_control())
            .priority(qos.priority())
            .express(qos.express())
            .await
            .map_err(|source| BusError::Declare {
                what: "publisher",
                key: key.clone(),
                source,
            })?;
        Ok(JsonPublisher {
            publisher,
            key,
            _message: PhantomData,
        })
    }

    /// Validates and publishes `msg`.
    pub async fn put(&self, msg: &T) -> Result<(), BusError> {
        let bytes = payload(&self.key, msg)?;
        self.publisher
            .put(bytes)
            .await
            .map_err(|source| BusError::Put {
                key: self.key.clone(),
                source,
            })
    }

    pub fn key(&self) -> &str {
        &self.key
    }

    /// Whether some subscriber (local or remote) matches the key now.
    pub async fn has_subscribers(&self) -> Result<bool, BusError> {
        self.publisher
            .matching_status()
            .await
            .map(|s| s.matching())
            .map_err(|source| BusError::Declare {
                what: "matching status",
                key: self.key.clone(),
                source,
            })
    }

    /// Waits until a subscriber matches (true) or `timeout` passes (false): lets a sender
    /// avoid publishing into the void while the network is still forming.
    pub async fn wait_for_subscribers(&self, timeout: Duration) -> Result<bool, BusError> {
        let deadline = Instant::now() + timeout;
        loop {
            if self.has_subscribers().await? {
                return Ok(true);
            }
            if Instant::now() >= deadline {
                return Ok(false);
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    }
}
