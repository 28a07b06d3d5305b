//! Pub→sub hop latency on loopback, the budget every networked control decision pays.
//!
//! Two zenoh sessions in one process (so one clock times both ends), peer mode,
//! multicast off: one listens on a free `tcp/127.0.0.1` port, the other connects; the
//! bytes cross a real TCP loopback connection. Each run sends N PartnerState messages
//! (~2 kB of JSON), one per period, after a warm-up, and times each from just before the
//! put to its arrival:
//!
//! - `raw`: pre-encoded bytes, timed in zenoh's subscriber callback (zenoh alone);
//! - `raw express`: the same with express (no batching), dyad's control-loop QoS;
//! - `round trip`: a ping answered from the other session's callback (raw, express);
//! - `typed`: `JsonPublisher::put` (validate + encode) to `TypedSubscriber::recv`
//!   (decode + validate + queue wake-up), dyad's state QoS: what a service sees;
//! - `encode`, `decode`: the typed path's CPU cost alone (validation included).
//!
//! Run (release, the numbers of a debug build mean little):
//!
//! ```text
//! cargo run --release -p dyad-bus --example hop -- [N] [period_us]
//! ```

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use dyad_bus::{
    JsonPublisher, Qos, RejectCounters,
    probe::{self, WARMUP, pair},
    subscribe,
};
use dyad_proto::{Header, Id, PartnerKind, PartnerState, encode, keys};

type Error = Box<dyn std::error::Error + Send + Sync>;

fn state(seq: u64) -> Result<PartnerState, Error> {
    let diag: [[f64; 6]; 6] =
        std::array::from_fn(|i| std::array::from_fn(|j| if i == j { 500.0 } else { 0.0 }));
    // Symmetric, diagonally dominant: SPD, with digits like a real Λ.
    let lambda: [[f64; 6]; 6] = std::array::from_fn(|i| {
        std::array::from_fn(|j| {
            if i == j {
                3.123456789 + i as f64
            } else {
                0.0123456789 * (i + j) as f64
            }
        })
    });
    let mut stiffness = lambda;
    for row in stiffness.iter_mut() {
        for x in row.iter_mut() {
            *x *= 500.0;
        }
    }
    let eye = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    Ok(PartnerState {
        header: Header::new(&Id::new("left")?, seq as f64 * 1e-3, seq),
        kind: PartnerKind::Robot,
        controller: "cartesian_computed_torque".into(),
        base_rotation: eye,
        grasp_point: [0.4721234, 0.0001234, 0.5873456],
        grasp_rotation: eye,
        apparent_mass: Some(lambda),
        kp: Some(diag),
        kd: Some(diag),
        own_kp: Some(diag),
        nominal_kp: Some(diag),
        stiffness,
        stiffness_position: None,
        nominal_stiffness_position: None,
        external_wrench: Some([0.1234567, -0.0512345, -9.7812345, 0.0212345, 0.3012345, 0.0]),
        pose_error: Some([1.234e-4, 2.345e-6, 6.1234e-3, 1.2e-7, -1.2345e-3, 3.4e-8]),
        applied_command: None,
        envelope: None,
        planned_ramps: vec![],
        rejected: Default::default(),
        safe_hold: false,
        jacobian: None,
        torque_rate_limit: None,
        torque_rate_used: None,
        tank: None,
    })
}

fn report(name: &str, mut d: Vec<Duration>) {
    if d.is_empty() {
        println!("{name:<12} no samples");
        return;
    }
    d.sort();
    let pct = |p: usize| d[(d.len() * p / 100).min(d.len() - 1)].as_secs_f64() * 1e6;
    println!(
        "{name:<12} n={:<5} p50={:>7.1} µs  p90={:>7.1} µs  p99={:>7.1} µs  max={:>8.1} µs",
        d.len(),
        pct(50),
        pct(90),
        pct(99),
        d[d.len() - 1].as_secs_f64() * 1e6
    );
}

/// dyad's typed path: validate + encode, decode + validate, queue.
async fn typed(n: usize, period: Duration) -> Result<Vec<Duration>, Error> {
    let (a, b) = pair().await?;
    let team = Id::new("bench")?;
    let key = keys::partner_state(&team, &Id::new("left")?);
    let total = WARMUP + n;
    let mut sub = subscribe::<PartnerState>(
        &a,
        &keys::all_partner_states(&team),
        Arc::new(RejectCounters::new()),
    )
    .await?;
    let publisher = JsonPublisher::<PartnerState>::declare(&b, key).await?;
    if !publisher
        .wait_for_subscribers(Duration::from_secs(5))
        .await?
    {
        return Err("no subscriber matched".into());
    }
    let sent = Arc::new(Mutex::new(vec![None::<Instant>; total]));
    let sent_rx = sent.clone();
    let receiver = tokio::spawn(async move {
        let mut lat = Vec::with_capacity(total);
        let deadline = Instant::now() + Duration::from_secs(60);
        while lat.len() < total && Instant::now() < deadline {
            match tokio::time::timeout(Duration::from_secs(2), sub.recv()).await {
                Ok(Some(r)) => {
                    let now = Instant::now();
                    let i = r.msg.header.seq as usize;
                    if let Some(Some(t0)) = sent_rx.lock().ok().and_then(|v| v.get(i).copied()) {
                        lat.push((i, now - t0));
                    }
                }
                _ => break,
            }
        }
        (lat, sub.counters().total())
    });
    let msgs: Vec<PartnerState> = (0..total)
        .map(|i| state(i as u64))
        .collect::<Result<_, _>>()?;
    let mut next = Instant::now();
    for (i, m) in msgs.iter().enumerate() {
        next += period;
        if let Ok(mut v) = sent.lock() {
            v[i] = Some(Instant::now());
        }
        publisher.put(m).await?;
        tokio::time::sleep_until(next.into()).await;
    }
    let (lat, rejected) = receiver.await?;
    if rejected > 0 {
        println!("(typed: {rejected} rejected)");
    }
    a.close().await?;
    b.close().await?;
    Ok(lat
        .into_iter()
        .filter(|(i, _)| *i >= WARMUP)
        .map(|(_, d)| d)
        .collect())
}

/// The typed path's own cost, without the network: validate + encode, decode + validate.
fn codec(n: usize) -> Result<(Vec<Duration>, Vec<Duration>), Error> {
    let msg = state(1)?;
    let bytes = encode(&msg);
    let (mut enc, mut dec) = (Vec::with_capacity(n), Vec::with_capacity(n));
    for _ in 0..n {
        let t0 = Instant::now();
        dyad_proto::Validate::validate(&msg)?;
        let b = encode(&msg);
        enc.push(t0.elapsed());
        std::hint::black_box(b);
        let t0 = Instant::now();
        let m = dyad_proto::decode::<PartnerState>(&bytes)?;
        dec.push(t0.elapsed());
        std::hint::black_box(m);
    }
    Ok((enc, dec))
}

#[tokio::main(flavor = "multi_thread")]
async fn main() -> Result<(), Error> {
    let mut args = std::env::args().skip(1);
    let n: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(2000);
    let period_us: u64 = args.next().map(|s| s.parse()).transpose()?.unwrap_or(1000);
    let period = Duration::from_micros(period_us);
    let bytes = encode(&state(0)?).len();
    println!(
        "pub→sub hop on tcp/127.0.0.1, {n} messages of {bytes} B JSON (PartnerState), one every {period_us} µs, after {WARMUP} warm-up"
    );
    let payload = encode(&state(0)?);
    report("raw", probe::hop(n, period, &payload, Qos::State).await?);
    report(
        "raw express",
        probe::hop(n, period, &payload, Qos::Command).await?,
    );
    report(
        "round trip",
        probe::round_trip(n, &payload, Qos::Command).await?,
    );
    report("typed", typed(n, period).await?);
    let (enc, dec) = codec(n)?;
    report("encode", enc);
    report("decode", dec);
    Ok(())
}
