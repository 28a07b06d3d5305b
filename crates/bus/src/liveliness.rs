//! Who is alive: each service holds a liveliness token on `dyad/<team>/alive/<id>` for its
//! lifetime; the coordinator watches `dyad/<team>/alive/*`. A token vanishes when it is
//! dropped, when its session closes, or when the connection to its process is lost, so
//! a crashed partner is noticed without waiting for its state to go stale.

use dyad_proto::{Id, Topic, keys};
use tokio::sync::mpsc;
use zenoh::liveliness::LivelinessToken;
use zenoh::sample::SampleKind;

use crate::BusError;

/// A change in the team's membership.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Liveness {
    Alive(Id),
    Gone(Id),
}

/// Declares `dyad/<team>/alive/<id>`; it lives as long as the returned token.
pub async fn declare_alive(
    session: &zenoh::Session,
    team: &Id,
    id: &Id,
) -> Result<LivelinessToken, BusError> {
    declare_token(session, &keys::alive(team, id)).await
}

/// Declares a liveliness token on `key` (e.g. the simulator's `dyad/sim/<world>/alive`).
pub async fn declare_token(
    session: &zenoh::Session,
    key: &str,
) -> Result<LivelinessToken, BusError> {
    let key = key.to_string();
    session
        .liveliness()
        .declare_token(key.clone())
        .await
        .map_err(|source| BusError::Declare {
            what: "liveliness token",
            key,
            source,
        })
}

/// Membership changes of one team, oldest first.
pub struct AliveWatcher {
    rx: mpsc::UnboundedReceiver<Liveness>,
    _subscriber: zenoh::pubsub::Subscriber<()>,
}

impl AliveWatcher {
    /// The next change; `None` once the session is closed.
    pub async fn recv(&mut self) -> Option<Liveness> {
        self.rx.recv().await
    }

    /// The next change if one is waiting.
    pub fn try_recv(&mut self) -> Option<Liveness> {
        self.rx.try_recv().ok()
    }
}

/// Watches `dyad/<team>/alive/*`, with history: tokens declared before the watch are
/// reported as `Alive` first. Unbounded: membership changes are rare and none may be lost.
pub async fn watch_alive(session: &zenoh::Session, team: &Id) -> Result<AliveWatcher, BusError> {
    let key = keys::all_alive(team);
    let (tx, rx) = mpsc::unbounded_channel();
    let expected_team = team.clone();
    let subscriber = session
        .liveliness()
        .declare_subscriber(key.clone())
        .history(true)
        .callback(move |sample| {
            let k = sample.key_expr().as_str();
            let id = match Topic::parse_in_team(k, &expected_team) {
                Ok(Topic::Alive { id, .. }) => id,
                Ok(_) => {
                    tracing::warn!(key = k, "liveliness token on a non-alive key");
                    return;
                }
                Err(r) => {
                    tracing::warn!(key = k, reason = r.reason.as_str(), detail = %r.detail, "rejected a liveliness token");
                    return;
                }
            };
            let change = match sample.kind() {
                SampleKind::Put => Liveness::Alive(id),
                SampleKind::Delete => Liveness::Gone(id),
            };
            // The receiver is gone only when the watcher was dropped: nothing to tell.
            let _ = tx.send(change);
        })
        .await
        .map_err(|source| BusError::Declare {
            what: "liveliness subscriber",
            key,
            source,
        })?;
    Ok(AliveWatcher {
        rx,
        _subscriber: subscriber,
    })
}
