//! Loopback latency probes: what one pub→sub hop and one round trip cost on this machine
//! with dyad's session settings, the yardstick for dyad's own latencies (the network
//! bench, `benches/network.rs`, and the `hop` example).
//!
//! Two sessions, one listening on a free `tcp/127.0.0.1` port and one connecting to it,
//! so the bytes cross a real TCP loopback connection; both in this process, so one clock
//! times both ends. Payloads are raw bytes: zenoh alone, no encoding or validation.
//!
//! A hop is timed by its two halves, [`send_hops`] and [`receive_hops`]: each put carries
//! its index and the UNIX time just before it (s, attachment), and the subscriber's
//! callback subtracts that from its own arrival time. [`hop`] runs both on a loopback
//! pair; two processes of one machine (one clock, whatever their network namespaces) run
//! one each on sessions of their own, e.g. across hosts through a router
//! (`tests/hosts/`).

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use zenoh::Wait;
use zenoh::bytes::Encoding;

use crate::{BusError, Qos, Session, ZenohSettings, free_local_port, open};

/// Messages sent before timing starts (connection warm-up, allocator, caches).
pub const WARMUP: usize = 200;

/// A hub session and a spoke connected to it, linked as two of a team's services are
/// (the low-latency transport, [`ZenohSettings::low_latency`]).
pub async fn pair() -> Result<(Session, Session), BusError> {
    let port = free_local_port()?;
    let hub = open(&ZenohSettings {
        low_latency: true,
        ..ZenohSettings::listen_on(port)
    })
    .await?;
    let spoke = open(&ZenohSettings {
        listen: vec![],
        low_latency: true,
        ..ZenohSettings::connect_to(port)
    })
    .await?;
    Ok((hub, spoke))
}

fn declare_err(key: &str) -> impl Fn(zenoh::Error) -> BusError + use<> {
    let key = key.to_string();
    move |source| BusError::Declare {
        what: "probe publisher or subscriber",
        key: key.clone(),
        source,
    }
}

async fn publisher(
    session: &Session,
    key: &str,
    qos: Qos,
) -> Result<zenoh::pubsub::Publisher<'static>, BusError> {
    let p = session
        .declare_publisher(key.to_string())
        .encoding(Encoding::APPLICATION_JSON)
        .congestion_control(qos.congestion_control())
        .priority(qos.priority())
        .express(qos.express())
        .await
        .map_err(declare_err(key))?;
    // The subscriber's declaration travels to us first; sending before it arrived would
    // time nothing.
    let deadline = Instant::now() + Duration::from_secs(5);
    while !p
        .matching_status()
        .await
        .map_err(declare_err(key))?
        .matching()
    {
        if Instant::now() > deadline {
            return Err(BusError::NoReply {
                key: key.to_string(),
                timeout: Duration::from_secs(5),
                last: None,
            });
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    Ok(p)
}

/// One-way hops: `n` messages of `payload` (after [`WARMUP`]), one every `period`, each
/// timed from just before the put to its arrival in zenoh's subscriber callback.
/// Messages lost (none expected on loopback) are left out.
pub async fn hop(
    n: usize,
    period: Duration,
    payload: &[u8],
    qos: Qos,
) -> Result<Vec<Duration>, BusError> {
    let (a, b) = pair().await?;
    let key = "dyad/probe/hop";
    let sink = receive_hops(&a, key, n).await?;
    send_hops(&b, key, n, period, payload, qos).await?;
    tokio::time::sleep(Duration::from_millis(200)).await;
    let hops = sink.hops();
    drop(sink);
    let _ = a.close().await;
    let _ = b.close().await;
    Ok(hops)
}

/// The sending half of a hop: once a subscriber of `key` matches (at most 5 s), puts
/// [`WARMUP`] + `n` messages of `payload`, one every `period`, each with its index and
/// the UNIX time just before the put ([`dyad_proto::unix_now`], s, as f64 bits) as its
/// attachment.
pub async fn send_hops(
    session: &Session,
    key: &str,
    n: usize,
    period: Duration,
    payload: &[u8],
    qos: Qos,
) -> Result<(), BusError> {
    let p = publisher(session, key, qos).await?;
    let mut next = Instant::now();
    for i in 0..WARMUP + n {
        next += period;
        let mut attachment = (i as u64).to_le_bytes().to_vec();
        attachment.extend_from_slice(&dyad_proto::unix_now().to_bits().to_le_bytes());
        p.put(payload.to_vec())
            .attachment(attachment)
            .wait()
            .map_err(|source| BusError::Put {
                key: key.to_string(),
                source,
            })?;
        tokio::time::sleep_until(next.into()).await;
    }
    Ok(())
}

/// The receiving half of a hop ([`receive_hops`]): subscribed while it lives.
pub struct HopSink {
    _subscriber: zenoh::pubsub::Subscriber<()>,
    arrivals: Arc<Mutex<Vec<Option<Duration>>>>,
}

impl HopSink {
    /// The hops timed so far, in the order sent, the warm-up left out.
    pub fn hops(&self) -> Vec<Duration> {
        let v = self.arrivals.lock().map(|v| v.clone()).unwrap_or_default();
        v.into_iter().skip(WARMUP).flatten().collect()
    }

    /// How many of the [`WARMUP`] + n messages arrived (the warm-up included).
    pub fn received(&self) -> usize {
        self.arrivals
            .lock()
            .map(|v| v.iter().flatten().count())
            .unwrap_or(0)
    }
}

/// Subscribes to `key` for the [`WARMUP`] + `n` messages of [`send_hops`]: each timed from
/// the UNIX time its attachment carries to its arrival in the callback (a clock behind
/// the sender's counts as zero).
pub async fn receive_hops(session: &Session, key: &str, n: usize) -> Result<HopSink, BusError> {
    let arrivals = Arc::new(Mutex::new(vec![None::<Duration>; WARMUP + n]));
    let sink = arrivals.clone();
    let subscriber = session
        .declare_subscriber(key.to_string())
        .callback(move |sample| {
            let now = dyad_proto::unix_now();
            let Some(bytes) = sample.attachment().map(|z| z.to_bytes()) else {
                return;
            };
            let (Some(i), Some(sent)) = (
                bytes
                    .get(..8)
                    .and_then(|b| <[u8; 8]>::try_from(b).ok())
                    .map(u64::from_le_bytes),
                bytes
                    .get(8..16)
                    .and_then(|b| <[u8; 8]>::try_from(b).ok())
                    .map(|b| f64::from_bits(u64::from_le_bytes(b))),
            ) else {
                return;
            };
            if let Ok(mut v) = sink.lock()
                && let Some(slot) = v.get_mut(i as usize)
            {
                *slot = Some(Duration::from_secs_f64((now - sent).max(0.0)));
            }
        })
        .await
        .map_err(declare_err(key))?;
    Ok(HopSink {
        _subscriber: subscriber,
        arrivals,
    })
}

/// Round trips: `n` pings of `payload` (after [`WARMUP`]), each answered from the other
/// session's subscriber callback, timed from the put to the answer's arrival.
pub async fn round_trip(n: usize, payload: &[u8], qos: Qos) -> Result<Vec<Duration>, BusError> {
    let (a, b) = pair().await?;
    let (ping, pong) = ("dyad/probe/ping", "dyad/probe/pong");
    // b's answer subscription first: the pong publisher waits until it matches.
    let (tx, rx) = std::sync::mpsc::channel::<Instant>();
    let _back = b
        .declare_subscriber(pong)
        .callback(move |_| {
            let _ = tx.send(Instant::now());
        })
        .await
        .map_err(declare_err(pong))?;
    let answer = publisher(&a, pong, qos).await?;
    let _echo = a
        .declare_subscriber(ping)
        .callback(move |sample| {
            let _ = answer.put(sample.payload().clone()).wait();
        })
        .await
        .map_err(declare_err(ping))?;
    let p = publisher(&b, ping, qos).await?;
    let mut out = Vec::with_capacity(n);
    for i in 0..WARMUP + n {
        let t0 = Instant::now();
        p.put(payload.to_vec())
            .wait()
            .map_err(|source| BusError::Put {
                key: ping.to_string(),
                source,
            })?;
        let back = tokio::task::block_in_place(|| rx.recv_timeout(Duration::from_secs(2)));
        match back {
            Ok(t1) if i >= WARMUP => out.push(t1 - t0),
            Ok(_) => {}
            Err(_) => {
                return Err(BusError::NoReply {
                    key: pong.to_string(),
                    timeout: Duration::from_secs(2),
                    last: None,
                });
            }
        }
    }
    let _ = a.close().await;
    let _ = b.close().await;
    Ok(out)
}

/// The `p`-th percentile (0–100) of `samples`, nearest rank; `None` when empty.
pub fn percentile(samples: &[Duration], p: f64) -> Option<Duration> {
    let mut s = samples.to_vec();
    s.sort();
    let rank = ((p / 100.0) * s.len() as f64).ceil() as usize;
    s.get(rank.clamp(1, s.len().max(1)) - 1).copied()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_are_nearest_rank() {
        let s: Vec<Duration> = (1..=100).map(Duration::from_micros).collect();
        assert_eq!(percentile(&s, 50.0), Some(Duration::from_micros(50)));
        assert_eq!(percentile(&s, 99.0), Some(Duration::from_micros(99)));
        assert_eq!(percentile(&s, 100.0), Some(Duration::from_micros(100)));
        assert_eq!(percentile(&s, 0.0), Some(Duration::from_micros(1)));
        assert_eq!(percentile(&[], 50.0), None);
    }

    #[tokio::test(flavor = "multi_thread")]
    async fn a_hop_and_a_round_trip_are_timed_on_loopback() {
        let hops = hop(20, Duration::from_millis(1), b"{}", Qos::Command)
            .await
            .unwrap();
        assert_eq!(hops.len(), 20, "no message lost on loopback");
        let trips = round_trip(20, b"{}", Qos::Command).await.unwrap();
        assert_eq!(trips.len(), 20, "every ping answered");
        // Timed, not judged: the figures are the bench's (a timing comparison between
        // two runs flakes on a shared machine); here each is a real, measured interval.
        assert!(hops.iter().chain(&trips).all(|d| *d > Duration::ZERO));
    }
}
