//! Typed, validated subscriptions: every sample is decoded and validated in zenoh's
//! callback; a refused one is counted per reason and logged, and never handed on.

use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use dyad_proto::{Message, RejectCounters, RejectReason, Rejection, Topic, check_key, decode};
use serde::{Deserialize, Serialize};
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

/// A key's message budget: a token bucket of `burst` messages refilled at `rate` per
/// second (wall clock). A message over it is dropped before it is decoded — counted as
/// `flooding` and reported through [`FloodLog`] — so a flood costs a hash look-up per
/// message, not a parse. Under the access-control policy every dyad key has one sender
/// (proto/README.md, *Security*), so a key's budget is its sender's.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Budget {
    /// Sustained messages per second on one key.
    pub rate: f64,
    /// Messages accepted at once above the sustained rate.
    pub burst: f64,
}

impl Budget {
    /// `rate` per second with a burst of a tenth of a second's worth (at least 10).
    pub fn per_second(rate: f64) -> Budget {
        Budget {
            rate,
            burst: (rate * 0.1).max(10.0),
        }
    }

    /// Positive and finite, or the config error to report.
    pub fn check(&self, what: &str) -> Result<(), String> {
        if !(self.rate.is_finite()
            && self.rate > 0.0
            && self.burst.is_finite()
            && self.burst >= 1.0)
        {
            return Err(format!(
                "{what}: budget rate {} /s and burst {} must be > 0 and ≥ 1",
                self.rate, self.burst
            ));
        }
        Ok(())
    }
}

/// The budgets of a service's subscriptions, by the class of key (`[budgets]` in each
/// service's config; messages per second per key). The defaults leave room for a
/// lock-step run at 20× real time: partner states at 100 Hz of sim time arrive at 2 kHz.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Budgets {
    /// Partner states (`…/partner/<id>/state`).
    pub state: f64,
    /// Gain commands (`…/partner/<id>/gains`).
    pub command: f64,
    /// Team and simulator status.
    pub status: f64,
    /// The control loop: joint states, torques, hand wrenches (1 kHz of sim time).
    pub control: f64,
    /// Events.
    pub event: f64,
}

impl Default for Budgets {
    fn default() -> Budgets {
        Budgets {
            state: 2_000.0,
            command: 200.0,
            status: 200.0,
            control: 50_000.0,
            event: 1_000.0,
        }
    }
}

impl Budgets {
    /// The budget of one class, as a bucket.
    pub fn state(&self) -> Budget {
        Budget::per_second(self.state)
    }
    pub fn command(&self) -> Budget {
        Budget::per_second(self.command)
    }
    pub fn status(&self) -> Budget {
        Budget::per_second(self.status)
    }
    pub fn control(&self) -> Budget {
        Budget::per_second(self.control)
    }
    pub fn event(&self) -> Budget {
        Budget::per_second(self.event)
    }

    /// Every rate positive and finite.
    pub fn check(&self) -> Result<(), String> {
        for (what, b) in [
            ("budgets.state", self.state()),
            ("budgets.command", self.command()),
            ("budgets.status", self.status()),
            ("budgets.control", self.control()),
            ("budgets.event", self.event()),
        ] {
            b.check(what)?;
        }
        Ok(())
    }
}

/// A key that went over its budget: what a service reports as a `flooding` event.
#[derive(Clone, Debug, PartialEq)]
pub struct Flood {
    pub key: String,
    /// Messages dropped unread on that key so far.
    pub dropped: u64,
    pub budget: Budget,
}

/// Which keys are flooding, shared by a service's subscriptions and read by its loop.
/// Edge-triggered: [`FloodLog::take_new`] returns a key once when it starts dropping, and
/// again only after it has kept within its budget for [`FloodLog::QUIET`].
#[derive(Debug, Default)]
pub struct FloodLog {
    inner: Mutex<FloodState>,
}

#[derive(Debug, Default)]
struct FloodState {
    /// Per key: dropped so far, last drop, reported since its last quiet spell, and the
    /// budget it went over.
    keys: HashMap<String, (u64, Instant, bool, Budget)>,
}

impl FloodLog {
    /// How long a key must keep within its budget before a new flood on it is reported.
    pub const QUIET: Duration = Duration::from_secs(1);

    pub fn new() -> FloodLog {
        FloodLog::default()
    }

    fn lock(&self) -> MutexGuard<'_, FloodState> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn dropped(&self, key: &str, now: Instant, budget: Budget) {
        let mut st = self.lock();
        let key = tracked(&st.keys, key);
        let e = entry(&mut st.keys, key, || (0, now, false, budget));
        if now.duration_since(e.1) > FloodLog::QUIET {
            e.2 = false;
        }
        e.0 += 1;
        e.1 = now;
    }

    /// Keys that started flooding since the last call, with the budgets they went over.
    pub fn take_new(&self) -> Vec<Flood> {
        let mut st = self.lock();
        let mut out = Vec::new();
        for (key, e) in st.keys.iter_mut() {
            if !e.2 {
                e.2 = true;
                out.push(Flood {
                    key: key.clone(),
                    dropped: e.0,
                    budget: e.3,
                });
            }
        }
        out.sort_by(|a, b| a.key.cmp(&b.key));
        out
    }

    /// Messages dropped over budget so far, over every key.
    pub fn total(&self) -> u64 {
        self.lock().keys.values().map(|e| e.0).sum()
    }
}

/// Keys a subscription tracks (budgets, queues). Beyond it — only a wildcard flooded with
/// made-up ids gets there — further keys share one bucket and one queue.
const MAX_TRACKED_KEYS: usize = 256;
/// The key the untracked keys share.
const OVERFLOW_KEY: &str = "<other keys>";

/// `key` itself while `map` tracks it or has room for it, else [`OVERFLOW_KEY`].
fn tracked<'a, V>(map: &HashMap<String, V>, key: &'a str) -> &'a str {
    if map.contains_key(key) || map.len() < MAX_TRACKED_KEYS {
        key
    } else {
        OVERFLOW_KEY
    }
}

/// `map[key]`, inserted with `new()` first if absent: the key is copied only then, not
/// for every message of a key already known.
fn entry<'m, V>(map: &'m mut HashMap<String, V>, key: &str, new: impl FnOnce() -> V) -> &'m mut V {
    if !map.contains_key(key) {
        map.insert(key.to_owned(), new());
    }
    map.get_mut(key).expect("inserted above")
}

/// Token buckets per key.
#[derive(Debug)]
struct Buckets {
    budget: Budget,
    keys: HashMap<String, (f64, Instant)>,
}

impl Buckets {
    fn new(budget: Budget) -> Buckets {
        Buckets {
            budget,
            keys: HashMap::new(),
        }
    }

    /// Takes one token of `key`'s bucket; false if it is empty.
    fn take(&mut self, key: &str, now: Instant) -> bool {
        let Budget { rate, burst } = self.budget;
        let key = tracked(&self.keys, key);
        let (tokens, last) = entry(&mut self.keys, key, || (burst, now));
        *tokens = (*tokens + now.duration_since(*last).as_secs_f64() * rate).min(burst);
        *last = now;
        if *tokens >= 1.0 {
            *tokens -= 1.0;
            true
        } else {
            false
        }
    }
}

/// How to subscribe.
pub struct SubscribeOptions<T> {
    /// Where refusals are counted (share one `Arc` across a service's subscriptions).
    pub counters: Arc<RejectCounters>,
    /// Messages held per key for a slow consumer; beyond it the oldest of that key is
    /// dropped (counted as `superseded`), since for dyad's streams the newest message
    /// supersedes older ones. 1: latest-wins, the consumer only ever sees the newest.
    pub capacity: usize,
    /// Refuse a message whose own id disagrees with the id in its key
    /// ([`dyad_proto::check_key`]: `wrong_sender`). On by default; only applies to keys
    /// that are dyad keys.
    pub check_key: bool,
    /// Each key's message budget (none: unlimited).
    pub budget: Option<Budget>,
    /// Where keys over their budget are reported.
    pub floods: Option<Arc<FloodLog>>,
    check: Option<Check<T>>,
}

impl<T> SubscribeOptions<T> {
    pub fn new(counters: Arc<RejectCounters>) -> SubscribeOptions<T> {
        SubscribeOptions {
            counters,
            capacity: 256,
            check_key: true,
            budget: None,
            floods: None,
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

    /// Drops, unread, a key's messages beyond `budget`, reporting the key to `floods`.
    pub fn budget(mut self, budget: Budget, floods: Arc<FloodLog>) -> SubscribeOptions<T> {
        self.budget = Some(budget);
        self.floods = Some(floods);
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

/// What a subscription's callback runs before handing a message on: the key's budget
/// (before anything is decoded), then decode + validation + checks, each refusal counted
/// and logged — at most [`LOG_BURST`] lines a second, then one line saying how many were
/// not logged, so a flood cannot turn into a flood of log writes.
struct Intake<T> {
    counters: Arc<RejectCounters>,
    check_key: bool,
    check: Option<Check<T>>,
    budget: Option<(Mutex<Buckets>, Arc<FloodLog>)>,
    log: Mutex<LogLimit>,
}

/// Refusals logged per second by one subscription before it only counts them.
const LOG_BURST: u32 = 10;

/// At most [`LOG_BURST`] refusal lines a second, then one line with how many were not
/// logged: for any loop that logs what it refuses from the bus (a subscription's intake,
/// a service's own checks), so that a flood is counted, not written out line by line.
#[derive(Debug)]
pub struct LogLimit {
    window: Instant,
    logged: u32,
    suppressed: u64,
}

impl Default for LogLimit {
    fn default() -> LogLimit {
        LogLimit {
            window: Instant::now(),
            logged: 0,
            suppressed: 0,
        }
    }
}

impl LogLimit {
    /// Whether to log one more line now; reports what was suppressed in the last window.
    pub fn allow(&mut self, now: Instant, key: &str) -> bool {
        if now.duration_since(self.window) >= Duration::from_secs(1) {
            if self.suppressed > 0 {
                tracing::warn!(
                    key,
                    suppressed = self.suppressed,
                    "more refusals in the last second than logged (all are counted)"
                );
            }
            self.window = now;
            self.logged = 0;
            self.suppressed = 0;
        }
        if self.logged < LOG_BURST {
            self.logged += 1;
            true
        } else {
            self.suppressed += 1;
            false
        }
    }
}

impl<T: Message> Intake<T> {
    fn new(options: SubscribeOptions<T>) -> Intake<T> {
        let SubscribeOptions {
            counters,
            check_key,
            budget,
            floods,
            check,
            ..
        } = options;
        Intake {
            counters,
            check_key,
            check,
            budget: budget.map(|b| {
                (
                    Mutex::new(Buckets::new(b)),
                    floods.unwrap_or_else(|| Arc::new(FloodLog::new())),
                )
            }),
            log: Mutex::new(LogLimit::default()),
        }
    }

    fn refuse(&self, key: &str, r: &Rejection, now: Instant) {
        self.counters.record(r.reason);
        let mut log = self.log.lock().unwrap_or_else(|e| e.into_inner());
        if log.allow(now, key) {
            tracing::warn!(
                key,
                msg_type = T::NAME,
                reason = r.reason.as_str(),
                detail = %r.detail,
                "rejected a message"
            );
        }
    }

    /// One sample: the message if it is within budget, valid and passes the checks.
    fn accept(&self, sample: &Sample) -> Option<Received<T>> {
        let arrived = Instant::now();
        let key = sample.key_expr().as_str();
        if sample.kind() == SampleKind::Delete {
            tracing::debug!(key, "ignoring a delete sample");
            return None;
        }
        if let Some((buckets, floods)) = &self.budget {
            let mut buckets = buckets.lock().unwrap_or_else(|e| e.into_inner());
            if !buckets.take(key, arrived) {
                floods.dropped(key, arrived, buckets.budget);
                self.counters.record(RejectReason::Flooding);
                return None;
            }
        }
        let bytes = sample.payload().to_bytes();
        let result = decode::<T>(&bytes).and_then(|msg| {
            if self.check_key && Topic::parse(key).is_ok() {
                check_key(key, &msg)?;
            }
            if let Some(check) = &self.check {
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
                self.refuse(key, &r, arrived);
                None
            }
        }
    }
}

/// Per-key bounded queues served in turn: within a key messages come out in arrival
/// order, across keys one at a time, so a burst on one key cannot delay another. A full
/// key drops its oldest item (counted as `superseded`). Closed when zenoh drops the
/// subscriber's callback (undeclared, or session closed).
struct Queue<T> {
    inner: Mutex<Lanes<T>>,
    capacity: usize,
    notify: Notify,
    closed: AtomicBool,
    dropped: AtomicU64,
    counters: Arc<RejectCounters>,
}

struct Lanes<T> {
    lanes: HashMap<String, VecDeque<T>>,
    /// Keys with waiting items, in the order they are served.
    turn: VecDeque<String>,
}

impl<T> Queue<T> {
    fn new(capacity: usize, counters: Arc<RejectCounters>) -> Queue<T> {
        Queue {
            inner: Mutex::new(Lanes {
                lanes: HashMap::new(),
                turn: VecDeque::new(),
            }),
            capacity,
            notify: Notify::new(),
            closed: AtomicBool::new(false),
            dropped: AtomicU64::new(0),
            counters,
        }
    }

    fn lock(&self) -> MutexGuard<'_, Lanes<T>> {
        // A panic while holding the lock cannot leave the lanes half-updated.
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn supersede(&self, n: u64) {
        if n > 0 {
            self.dropped.fetch_add(n, Ordering::Relaxed);
            self.counters.record_n(RejectReason::Superseded, n);
        }
    }

    fn push(&self, key: &str, item: T) {
        let mut dropped = 0;
        {
            let mut q = self.lock();
            let key = tracked(&q.lanes, key);
            let Lanes { lanes, turn } = &mut *q;
            let lane = entry(lanes, key, VecDeque::new);
            if lane.is_empty() {
                turn.push_back(key.to_string());
            }
            while lane.len() >= self.capacity {
                lane.pop_front();
                dropped += 1;
            }
            lane.push_back(item);
        }
        self.supersede(dropped);
        self.notify.notify_one();
    }

    fn close(&self) {
        self.closed.store(true, Ordering::Release);
        self.notify.notify_one();
    }

    fn try_pop(&self) -> Option<T> {
        let mut q = self.lock();
        let Lanes { lanes, turn } = &mut *q;
        while let Some(key) = turn.pop_front() {
            let Some(lane) = lanes.get_mut(&key) else {
                continue;
            };
            if let Some(item) = lane.pop_front() {
                if !lane.is_empty() {
                    turn.push_back(key);
                }
                return Some(item);
            }
        }
        None
    }

    /// The newest waiting item, discarding every older one (for a one-key stream whose
    /// consumer only needs the current value).
    fn pop_latest(&self) -> Option<T> {
        let (last, older) = {
            let mut q = self.lock();
            let Lanes { lanes, turn } = &mut *q;
            let mut waiting: Vec<T> = Vec::new();
            for key in turn.drain(..) {
                if let Some(lane) = lanes.get_mut(&key) {
                    waiting.extend(lane.drain(..));
                }
            }
            let last = waiting.pop();
            (last, waiting.len() as u64)
        };
        self.supersede(older);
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
    let queue = Arc::new(Queue::new(options.capacity, options.counters.clone()));
    // Dropped with zenoh's callback (undeclared, or the session closed): closes the queue.
    let guard = CloseOnDrop(queue.clone());
    let inner = subscribe_callback(session, key, options, move |r| {
        let key = r.key.clone();
        guard.0.push(&key, r)
    })
    .await?;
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
    let intake = Intake::new(options);
    let subscriber = session
        .declare_subscriber(key.to_string())
        .callback(move |sample| {
            if let Some(r) = intake.accept(&sample) {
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
mod tests;
