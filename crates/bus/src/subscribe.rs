//! Typed, validated subscriptions: every sample is decoded and validated in zenoh's
//! callback; a refused one is counted per reason and logged, and never handed on.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use dyad_proto::{Message, RejectCounters, Rejection, Topic, check_key, decode};
use tokio::sync::Notify;
use zenoh::sample::{Sample, SampleKind};

use crate::BusError;

/// A valid message and the key it came on (which names the partner for wildcard
/// subscriptions such as `dyad/<team>/partner/*/state`).
#[derive(Clone, Debug, PartialEq)]
pub struct Received<T> {
    pub key: String,
    pub msg: T,
    /// When zenoh handed the sample over, before any queueing (this process's monotonic
    /// clock): what latencies are timed with.
    pub arrived: Instant,
}

/// An extra check run on each decoded message with its key, e.g. freshness against the
/// receiver's clock. A refusal is counted and logged like a validation failure.
pub type Check<T> = Arc<dyn Fn(&str, &T) -> Result<(), Rejection> + Send + Sync>;

/// How to subscribe.
pub struct SubscribeOptions<T> {
    /// Where refusals are counted (share one `Arc` across a service's subscriptions).
    pub counters: Arc<RejectCounters>,
    /// Messages held for a slow consumer; beyond it the oldest is dropped (and counted),
    /// since for dyad's streams the newest message supersedes older ones.
    pub capacity: usize,
    /// Refuse a message whose own id disagrees with the id in its key
    /// ([`dyad_proto::check_key`]: `wrong_sender`). On by default; only applies to keys
    /// that are dyad keys.
    pub check_key: bool,
    check: Option<Check<T>>,
}

impl<T> SubscribeOptions<T> {
    pub fn new(counters: Arc<RejectCounters>) -> SubscribeOptions<T> {
        SubscribeOptions {
            counters,
            capacity: 256,
            check_key: true,
            check: None,
        }
    }

    pub fn capacity(mut self, capacity: usize) -> SubscribeOptions<T> {
        self.capacity = capacity.max(1);
        self
    }

    pub fn check_key(mut self, on: bool) -> SubscribeOptions<T> {
        self.check_key = on;
        self
    }

    /// Adds a check on each message (after validation).
    pub fn check(
        mut self,
        f: impl Fn(&str, &T) -> Result<(), Rejection> + Send + Sync + 'static,
    ) -> SubscribeOptions<T> {
        self.check = Some(Arc::new(f));
        self
    }
}

impl<T> Default for SubscribeOptions<T> {
    fn default() -> SubscribeOptions<T> {
        SubscribeOptions::new(Arc::new(RejectCounters::new()))
    }
}

/// Decodes, validates and checks one sample; counts and logs a refusal.
fn accept<T: Message>(
    sample: &Sample,
    counters: &RejectCounters,
    check_key_on: bool,
    check: Option<&Check<T>>,
) -> Option<Received<T>> {
    let arrived = Instant::now();
    let key = sample.key_expr().as_str();
    if sample.kind() == SampleKind::Delete {
        tracing::debug!(key, "ignoring a delete sample");
        return None;
    }
    let bytes = sample.payload().to_bytes();
    let result = decode::<T>(&bytes).and_then(|msg| {
        if check_key_on && Topic::parse(key).is_ok() {
            check_key(key, &msg)?;
        }
        if let Some(check) = check {
            check(key, &msg)?;
        }
        Ok(msg)
    });
    match result {
        Ok(msg) => Some(Received {
            key: key.to_string(),
            msg,
            arrived,
        }),
        Err(r) => {
            counters.record(r.reason);
            tracing::warn!(
                key,
                msg_type = T::NAME,
                reason = r.reason.as_str(),
                detail = %r.detail,
                "rejected a message"
            );
            None
        }
    }
}

/// A bounded queue that drops its oldest item when full; closed when zenoh drops the
/// subscriber's callback (undeclared, or session closed).
struct Queue<T> {
    items: Mutex<VecDeque<T>>,
    capacity: usize,
    notify: Notify,
    closed: AtomicBool,
    dropped: AtomicU64,
}

impl<T> Queue<T> {
    fn new(capacity: usize) -> Queue<T> {
        Queue {
            items: Mutex::new(VecDeque::with_capacity(capacity.min(1024))),
            capacity,
            notify: Notify::new(),
            closed: AtomicBool::new(false),
            dropped: AtomicU64::new(0),
        }
    }

    fn lock(&self) -> MutexGuard<'_, VecDeque<T>> {
        // A panic while holding the lock cannot leave a VecDeque half-updated.
        self.items.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn push(&self, item: T) {
        {
            let mut items = self.lock();
            if items.len() >= self.capacity {
                items.pop_front();
                self.dropped.fetch_add(1, Ordering::Relaxed);
            }
            items.push_back(item);
        }
        self.notify.notify_one();
    }

    fn close(&self) {
        self.closed.store(true, Ordering::Release);
        self.notify.notify_one();
    }

    fn try_pop(&self) -> Option<T> {
        self.lock().pop_front()
    }

    fn pop_latest(&self) -> Option<T> {
        let mut items = self.lock();
        let last = items.pop_back();
        let older = items.len() as u64;
        items.clear();
        self.dropped.fetch_add(older, Ordering::Relaxed);
        last
    }

    async fn pop(&self) -> Option<T> {
        loop {
            if let Some(item) = self.try_pop() {
                return Some(item);
            }
            if self.closed.load(Ordering::Acquire) {
                return None;
            }
            // notify_one stores a permit if nobody waits, so a push between the check
            // above and this await is not missed.
            self.notify.notified().await;
        }
    }
}

/// Closes the queue when zenoh drops the callback that owns this.
struct CloseOnDrop<T>(Arc<Queue<T>>);

impl<T> Drop for CloseOnDrop<T> {
    fn drop(&mut self) {
        self.0.close();
    }
}

/// A subscription that yields only valid messages.
pub struct TypedSubscriber<T> {
    queue: Arc<Queue<Received<T>>>,
    /// The subscription filling the queue (its counters and key).
    inner: CallbackSubscriber,
}

impl<T: Message> TypedSubscriber<T> {
    /// The next valid message; `None` once the subscription or session is closed.
    pub async fn recv(&mut self) -> Option<Received<T>> {
        self.queue.pop().await
    }

    /// [`TypedSubscriber::recv`], polling for up to `spin` first (yielding the core to
    /// other runnable threads between polls) before parking. For a lock-step loop whose
    /// answer comes back within tens of microseconds: parking and being woken again costs
    /// more than that on a virtual machine, where an idle core halts.
    pub async fn recv_spinning(&mut self, spin: Duration) -> Option<Received<T>> {
        let until = Instant::now() + spin;
        loop {
            if let Some(r) = self.queue.try_pop() {
                return Some(r);
            }
            if self.queue.closed.load(Ordering::Acquire) || Instant::now() >= until {
                return self.queue.pop().await;
            }
            std::thread::yield_now();
        }
    }

    /// The next valid message if one is waiting.
    pub fn try_recv(&mut self) -> Option<Received<T>> {
        self.queue.try_pop()
    }

    /// The newest waiting message, discarding older ones (counted as dropped): for
    /// consumers that only need the current state.
    pub fn latest(&mut self) -> Option<Received<T>> {
        self.queue.pop_latest()
    }

    pub fn counters(&self) -> &Arc<RejectCounters> {
        self.inner.counters()
    }

    /// Valid messages discarded because the consumer fell behind.
    pub fn dropped(&self) -> u64 {
        self.queue.dropped.load(Ordering::Relaxed)
    }

    /// The key expression subscribed to.
    pub fn key(&self) -> &str {
        self.inner.key()
    }
}

/// Subscribes to `key` (wildcards allowed) with default options and shared `counters`.
pub async fn subscribe<T: Message>(
    session: &zenoh::Session,
    key: &str,
    counters: Arc<RejectCounters>,
) -> Result<TypedSubscriber<T>, BusError> {
    subscribe_with(session, key, SubscribeOptions::new(counters)).await
}

/// Subscribes to `key` with explicit options.
pub async fn subscribe_with<T: Message>(
    session: &zenoh::Session,
    key: &str,
    options: SubscribeOptions<T>,
) -> Result<TypedSubscriber<T>, BusError> {
    let queue = Arc::new(Queue::new(options.capacity));
    // Dropped with zenoh's callback (undeclared, or the session closed): closes the queue.
    let guard = CloseOnDrop(queue.clone());
    let inner = subscribe_callback(session, key, options, move |r| guard.0.push(r)).await?;
    Ok(TypedSubscriber { queue, inner })
}

/// A subscription that calls a function with each valid message; undeclared on drop.
pub struct CallbackSubscriber {
    counters: Arc<RejectCounters>,
    key: String,
    _subscriber: zenoh::pubsub::Subscriber<()>,
}

impl CallbackSubscriber {
    pub fn counters(&self) -> &Arc<RejectCounters> {
        &self.counters
    }

    pub fn key(&self) -> &str {
        &self.key
    }
}

/// Subscribes to `key` and calls `f` with each valid message, on zenoh's receiving
/// thread: `f` must be quick and must not block (hand work to a channel or task).
pub async fn subscribe_callback<T: Message>(
    session: &zenoh::Session,
    key: &str,
    options: SubscribeOptions<T>,
    f: impl Fn(Received<T>) + Send + Sync + 'static,
) -> Result<CallbackSubscriber, BusError> {
    let counters = options.counters.clone();
    let SubscribeOptions {
        counters: cb_counters,
        check_key,
        check,
        ..
    } = options;
    let subscriber = session
        .declare_subscriber(key.to_string())
        .callback(move |sample| {
            if let Some(r) = accept(&sample, &cb_counters, check_key, check.as_ref()) {
                f(r);
            }
        })
        .await
        .map_err(|source| BusError::Declare {
            what: "subscriber",
            key: key.to_string(),
            source,
        })?;
    Ok(CallbackSubscriber {
        counters,
        key: key.to_string(),
        _subscriber: subscriber,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn queue_drops_oldest_and_closes() {
        let q = Arc::new(Queue::new(2));
        q.push(1);
        q.push(2);
        q.push(3);
        assert_eq!(q.dropped.load(Ordering::Relaxed), 1);
        assert_eq!(q.pop().await, Some(2));
        assert_eq!(q.pop().await, Some(3));
        let q2 = q.clone();
        let waiter = tokio::spawn(async move { q2.pop().await });
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
        q.push(4);
        assert_eq!(waiter.await.unwrap(), Some(4));
        q.push(5);
        q.push(6);
        assert_eq!(q.pop_latest(), Some(6));
        assert_eq!(q.dropped.load(Ordering::Relaxed), 2);
        drop(CloseOnDrop(q.clone()));
        assert_eq!(q.pop().await, None);
    }
}
