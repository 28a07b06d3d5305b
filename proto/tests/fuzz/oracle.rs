//! What every payload must satisfy (a message or a refusal with a reason, accepted ones
//! surviving a round trip), tallied per outcome, and the seeded runner that feeds it.

use super::*;

/// Counts and extremes over a run of cases.
#[derive(Default)]
pub(super) struct Stats {
    pub(super) cases: u64,
    pub(super) decodes: u64,
    pub(super) accepted: u64,
    pub(super) refused: BTreeMap<&'static str, u64>,
    /// Slowest single check (decode, plus the round trip when accepted) and what it was.
    pub(super) max: Duration,
    pub(super) max_what: String,
    /// Cases whose substituted number had to be refused, and were.
    pub(super) must_refuse: u64,
}

impl Stats {
    pub(super) fn print(&self, title: &str, wall: Duration) {
        println!(
            "{title}: {} cases, {} decodes in {:.2} s; {} accepted, {} refused",
            self.cases,
            self.decodes,
            wall.as_secs_f64(),
            self.accepted,
            self.refused.values().sum::<u64>()
        );
        for (reason, n) in &self.refused {
            println!("  {reason:<14} {n:>9}");
        }
        println!(
            "  numbers replaced by NaN / ±inf / ±1e999 / ±1e13 / huge exponents: {} cases, all refused",
            self.must_refuse
        );
        println!(
            "  slowest check: {:.1} µs ({})",
            self.max.as_secs_f64() * 1e6,
            self.max_what
        );
    }
}

pub(super) fn shorten(s: &str, n: usize) -> String {
    if s.len() <= n {
        return s.to_string();
    }
    let mut end = n;
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}… ({} bytes)", &s[..end], s.len())
}

/// Decodes `bytes` as `T` and checks the properties: a refusal has a reason and a detail;
/// an accepted message validates again, encodes, and decodes back to an equal value.
pub(super) fn check_as<T: Message + PartialEq + Debug>(
    bytes: &[u8],
    stats: &RefCell<Stats>,
    what: &dyn Fn() -> String,
) -> Result<Result<(), RejectReason>, TestCaseError> {
    let started = Instant::now();
    let outcome = match decode::<T>(bytes) {
        Ok(msg) => {
            prop_assert!(
                msg.validate().is_ok(),
                "{} accepted but does not re-validate: {}",
                T::NAME,
                what()
            );
            let encoded = try_encode(&msg)
                .map_err(|e| TestCaseError::fail(format!("{} does not encode: {e}", T::NAME)))?;
            match decode::<T>(&encoded) {
                Ok(back) => prop_assert_eq!(&back, &msg, "{} round trip: {}", T::NAME, what()),
                Err(r) => prop_assert!(
                    false,
                    "{} accepted, its encoding refused ({r}): {}\nencoded: {}",
                    T::NAME,
                    what(),
                    String::from_utf8_lossy(&encoded)
                ),
            }
            Ok(())
        }
        Err(r) => {
            prop_assert!(
                !r.detail.is_empty(),
                "{} refusal without detail: {r}",
                T::NAME
            );
            prop_assert!(
                r.detail.len() <= dyad_proto::validate::MAX_DETAIL,
                "{} refusal with a detail of {} bytes",
                T::NAME,
                r.detail.len()
            );
            Err(r.reason)
        }
    };
    let took = started.elapsed();
    let mut s = stats.borrow_mut();
    s.decodes += 1;
    match outcome {
        Ok(()) => s.accepted += 1,
        Err(r) => *s.refused.entry(r.as_str()).or_default() += 1,
    }
    if took > s.max {
        // A new record: time it again, so that a preempted thread (the tests share two
        // cores) does not pass for a slow input. The record is the fastest of four.
        let again = (0..3)
            .map(|_| {
                let t = Instant::now();
                if let Ok(msg) = decode::<T>(bytes) {
                    let _ = decode::<T>(&try_encode(&msg).unwrap_or_default());
                }
                t.elapsed()
            })
            .min()
            .unwrap_or(took);
        let took = took.min(again);
        if took > s.max {
            s.max = took;
            s.max_what = format!("{}: {}", T::NAME, shorten(&what(), 160));
        }
    }
    Ok(outcome)
}

pub(super) const TYPES: [&str; 9] = [
    "PartnerState",
    "GainCommand",
    "TeamStatus",
    "TeamClock",
    "Event",
    "PartnerConfig",
    "JointState",
    "HumanWrench",
    "SimStatus",
];

pub(super) fn check_named(
    t: &str,
    bytes: &[u8],
    stats: &RefCell<Stats>,
    what: &dyn Fn() -> String,
) -> Result<Result<(), RejectReason>, TestCaseError> {
    match t {
        "PartnerState" => check_as::<PartnerState>(bytes, stats, what),
        "GainCommand" => check_as::<GainCommand>(bytes, stats, what),
        "TeamStatus" => check_as::<TeamStatus>(bytes, stats, what),
        "TeamClock" => check_as::<TeamClock>(bytes, stats, what),
        "Event" => check_as::<Event>(bytes, stats, what),
        "PartnerConfig" => check_as::<PartnerConfig>(bytes, stats, what),
        "JointState" => check_as::<JointState>(bytes, stats, what),
        "HumanWrench" => check_as::<HumanWrench>(bytes, stats, what),
        "SimStatus" => check_as::<SimStatus>(bytes, stats, what),
        other => panic!("unknown message type {other}"),
    }
}

/// Decodes `bytes` as every message type.
pub(super) fn check_all(
    bytes: &[u8],
    stats: &RefCell<Stats>,
    what: &dyn Fn() -> String,
) -> TestCaseResult {
    for t in TYPES {
        let _outcome = check_named(t, bytes, stats, what)?;
    }
    Ok(())
}

pub(super) fn seed() -> u64 {
    std::env::var("DYAD_FUZZ_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(0x00d1_ad00_f022)
}

/// Runs `cases` cases of `strategy` through `test`, seeded (reproducible), without
/// writing regression files into the tree.
pub(super) fn run<S: Strategy>(
    name: &str,
    cases: u32,
    salt: u64,
    strategy: S,
    stats: &RefCell<Stats>,
    test: impl Fn(S::Value) -> TestCaseResult,
) where
    S::Value: Debug,
{
    let config = Config {
        cases,
        failure_persistence: None,
        max_shrink_iters: 2048,
        ..Config::default()
    };
    let mut seed_bytes = [0u8; 32];
    seed_bytes[..8].copy_from_slice(&seed().to_le_bytes());
    seed_bytes[8..16].copy_from_slice(&salt.to_le_bytes());
    let rng = TestRng::from_seed(RngAlgorithm::ChaCha, &seed_bytes);
    let mut runner = TestRunner::new_with_rng(config, rng);
    let result = runner.run(&strategy, |v| {
        stats.borrow_mut().cases += 1;
        test(v)
    });
    if let Err(e) = result {
        panic!(
            "{name} (DYAD_FUZZ_SEED={}): {}",
            seed(),
            shorten(&e.to_string(), 4000)
        );
    }
}
