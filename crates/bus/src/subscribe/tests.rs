use super::*;

/// A burst of refusals logs LOG_BURST lines, then only counts, until the next second.
#[test]
fn a_log_limit_lets_a_burst_through_then_counts_until_the_next_second() {
    let t0 = Instant::now();
    let mut limit = LogLimit {
        window: t0,
        ..LogLimit::default()
    };
    let logged = (0..100).filter(|_| limit.allow(t0, "k")).count();
    assert_eq!(logged, LOG_BURST as usize);
    assert_eq!(limit.suppressed, 100 - u64::from(LOG_BURST));
    assert!(!limit.allow(t0 + Duration::from_millis(999), "k"));
    assert!(limit.allow(t0 + Duration::from_secs(1), "k"));
    assert_eq!(limit.suppressed, 0);
}

#[tokio::test]
async fn queue_drops_oldest_and_closes() {
    let counters = Arc::new(RejectCounters::new());
    let q = Arc::new(Queue::new(2, counters.clone()));
    q.push("k", 1);
    q.push("k", 2);
    q.push("k", 3);
    assert_eq!(q.dropped.load(Ordering::Relaxed), 1);
    assert_eq!(counters.get(RejectReason::Superseded), 1);
    assert_eq!(q.pop().await, Some(2));
    assert_eq!(q.pop().await, Some(3));
    let q2 = q.clone();
    let waiter = tokio::spawn(async move { q2.pop().await });
    tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    q.push("k", 4);
    assert_eq!(waiter.await.unwrap(), Some(4));
    q.push("k", 5);
    q.push("k", 6);
    assert_eq!(q.pop_latest(), Some(6));
    assert_eq!(q.dropped.load(Ordering::Relaxed), 2);
    assert_eq!(counters.get(RejectReason::Superseded), 2);
    drop(CloseOnDrop(q.clone()));
    assert_eq!(q.pop().await, None);
}

#[test]
fn a_burst_on_one_key_does_not_delay_another() {
    let q = Queue::new(1000, Arc::new(RejectCounters::new()));
    for i in 0..500 {
        q.push("flood", ("flood", i));
    }
    q.push("genuine", ("genuine", 0));
    // Served in turn: the genuine message comes second, not after 500 others.
    assert_eq!(q.try_pop(), Some(("flood", 0)));
    assert_eq!(q.try_pop(), Some(("genuine", 0)));
    assert_eq!(q.try_pop(), Some(("flood", 1)));
    // Within a key, arrival order.
    let rest: Vec<i32> = std::iter::from_fn(|| q.try_pop()).map(|(_, i)| i).collect();
    assert_eq!(rest, (2..500).collect::<Vec<_>>());
}

#[test]
fn latest_wins_keeps_one_per_key() {
    let counters = Arc::new(RejectCounters::new());
    let q = Queue::new(1, counters.clone());
    for i in 0..10 {
        q.push("a", i);
        q.push("b", 100 + i);
    }
    assert_eq!(q.try_pop(), Some(9));
    assert_eq!(q.try_pop(), Some(109));
    assert_eq!(q.try_pop(), None);
    assert_eq!(counters.get(RejectReason::Superseded), 18);
}

#[test]
fn a_key_over_its_budget_is_dropped_and_reported_once() {
    let budget = Budget {
        rate: 100.0,
        burst: 10.0,
    };
    let mut buckets = Buckets::new(budget);
    let floods = FloodLog::new();
    let t0 = Instant::now();
    let mut taken = 0;
    for _ in 0..1000 {
        if buckets.take("dyad/t/partner/a/state", t0) {
            taken += 1;
        } else {
            floods.dropped("dyad/t/partner/a/state", t0, budget);
        }
    }
    // The burst only, at one instant; another key has its own bucket.
    assert_eq!(taken, 10);
    assert!(buckets.take("dyad/t/partner/b/state", t0));
    // Refilled at the rate: 0.5 s later, 50 more.
    let t1 = t0 + Duration::from_millis(500);
    let more = (0..1000)
        .filter(|_| buckets.take("dyad/t/partner/a/state", t1))
        .count();
    assert_eq!(more, 10, "capped at the burst");
    let new = floods.take_new();
    assert_eq!(new.len(), 1);
    assert_eq!(new[0].dropped, 990);
    assert_eq!(new[0].budget, budget);
    assert!(floods.take_new().is_empty(), "reported once");
    assert_eq!(floods.total(), 990);
}

#[test]
fn made_up_keys_share_one_bucket_beyond_the_tracked_ones() {
    let mut buckets = Buckets::new(Budget {
        rate: 1.0,
        burst: 1.0,
    });
    let t0 = Instant::now();
    for i in 0..MAX_TRACKED_KEYS {
        assert!(buckets.take(&format!("k{i}"), t0));
    }
    assert!(buckets.take("one more", t0));
    assert!(
        !buckets.take("and another", t0),
        "shares the overflow bucket"
    );
    assert_eq!(buckets.keys.len(), MAX_TRACKED_KEYS + 1);
}
