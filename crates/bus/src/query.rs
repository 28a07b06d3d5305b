//! Request/reply: a service answers a key (`dyad/<team>/query/team`, a partner's config)
//! with a JSON message computed on demand; a client gets it, validated, within a timeout.

use std::sync::Arc;
use std::time::Duration;

use dyad_proto::{Message, RejectCounters, Rejection, decode};
use zenoh::bytes::Encoding;

use crate::{BusError, Received};

/// A queryable; it answers until dropped.
pub struct Served {
    key: String,
    _queryable: zenoh::query::Queryable<()>,
}

impl Served {
    pub fn key(&self) -> &str {
        &self.key
    }
}

/// Answers queries on `key` (concrete, no wildcards) with `reply(query_key)`. An `Err`
/// text, or a reply that fails its own validation, goes back as a zenoh error reply.
/// `reply` runs on zenoh's thread: it should only read prepared state.
pub async fn serve_json<T: Message>(
    session: &zenoh::Session,
    key: &str,
    reply: impl Fn(&str) -> Result<T, String> + Send + Sync + 'static,
) -> Result<Served, BusError> {
    let reply_key = key.to_string();
    let queryable = session
        .declare_queryable(key.to_string())
        .callback(move |query| {
            let asked = query.key_expr().as_str().to_string();
            let answer = reply(&asked).and_then(|msg| {
                msg.validate()
                    .map_err(|r| format!("{} failed its own validation: {r}", T::NAME))?;
                dyad_proto::try_encode(&msg).map_err(|e| e.to_string())
            });
            let sent = match answer {
                Ok(bytes) => zenoh::Wait::wait(
                    query
                        .reply(reply_key.clone(), bytes)
                        .encoding(Encoding::APPLICATION_JSON),
                ),
                Err(message) => {
                    tracing::warn!(key = %reply_key, asked, %message, "answering a query with an error");
                    zenoh::Wait::wait(query.reply_err(message))
                }
            };
            if let Err(e) = sent {
                tracing::warn!(key = %reply_key, error = %e, "could not reply to a query");
            }
        })
        .await
        .map_err(|source| BusError::Declare {
            what: "queryable",
            key: key.to_string(),
            source,
        })?;
    Ok(Served {
        key: key.to_string(),
        _queryable: queryable,
    })
}

/// Replies to `selector` within `timeout`, validated: the valid ones, and the refusals
/// (counted in `counters` and logged).
async fn collect<T: Message>(
    session: &zenoh::Session,
    selector: &str,
    timeout: Duration,
    counters: &RejectCounters,
    first_only: bool,
) -> Result<(Vec<Received<T>>, Option<Rejection>, Option<String>), BusError> {
    let replies = session
        .get(selector)
        .timeout(timeout)
        .await
        .map_err(|source| BusError::Query {
            key: selector.to_string(),
            source,
        })?;
    let mut valid = Vec::new();
    let mut last_rejection = None;
    let mut last_error = None;
    // zenoh ends the reply stream at its own timeout; the outer one is a safety net.
    let _ = tokio::time::timeout(timeout + Duration::from_millis(500), async {
        while let Ok(reply) = replies.recv_async().await {
            match reply.result() {
                Ok(sample) => {
                    let key = sample.key_expr().as_str().to_string();
                    match decode::<T>(&sample.payload().to_bytes()) {
                        Ok(msg) => {
                            valid.push(Received {
                                key,
                                msg,
                                arrived: std::time::Instant::now(),
                            });
                            if first_only {
                                return;
                            }
                        }
                        Err(r) => {
                            counters.record(r.reason);
                            tracing::warn!(key, msg_type = T::NAME, reason = r.reason.as_str(), detail = %r.detail, "rejected a reply");
                            last_rejection = Some(r);
                        }
                    }
                }
                Err(e) => {
                    let text = e.payload().try_to_string().map(|s| s.into_owned()).unwrap_or_else(|_| "(binary error payload)".into());
                    tracing::warn!(selector, error = %text, "error reply");
                    last_error = Some(text);
                }
            }
        }
    })
    .await;
    Ok((valid, last_rejection, last_error))
}

/// The first valid reply to `selector` within `timeout`.
pub async fn get_json<T: Message>(
    session: &zenoh::Session,
    selector: &str,
    timeout: Duration,
) -> Result<Received<T>, BusError> {
    let counters = RejectCounters::new();
    get_json_counted(session, selector, timeout, &counters).await
}

/// [`get_json`], counting refused replies in `counters`.
pub async fn get_json_counted<T: Message>(
    session: &zenoh::Session,
    selector: &str,
    timeout: Duration,
    counters: &RejectCounters,
) -> Result<Received<T>, BusError> {
    let (mut valid, last, error) = collect(session, selector, timeout, counters, true).await?;
    if let Some(first) = valid.pop() {
        return Ok(first);
    }
    match (error, last) {
        (Some(message), None) => Err(BusError::ReplyError {
            key: selector.to_string(),
            message,
        }),
        (_, last) => Err(BusError::NoReply {
            key: selector.to_string(),
            timeout,
            last,
        }),
    }
}

/// Every valid reply to `selector` (e.g. `dyad/<team>/query/partner/*/config`) that
/// arrives within `timeout`; refused ones are counted in `counters`.
pub async fn get_json_all<T: Message>(
    session: &zenoh::Session,
    selector: &str,
    timeout: Duration,
    counters: &Arc<RejectCounters>,
) -> Result<Vec<Received<T>>, BusError> {
    Ok(collect(session, selector, timeout, counters, false)
        .await?
        .0)
}
