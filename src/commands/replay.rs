//! `dyad replay FILE.mcap [--speed X]`: publishes a recording (`--record` of `dyad demo`,
//! `sim` or `coordinator`) back onto a bus, each message on its topic with its recorded
//! bytes, at the recorded spacing (log times) divided by X — so a coordinator can be run
//! against a recorded team (`--only 'dyad/*/partner/*/state' --only 'dyad/sim/**'`).
//!
//! Only topics that are dyad wire keys are published: the recorder's derived channels
//! (`dyad-record/…`) are skipped. Headers are left as recorded (stamps, seqs, senders).
//! Every put blocks under congestion instead of dropping (even a partner state's, which
//! drops live), so a subscriber that keeps up receives every replayed message.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use dyad_bus::{Qos, ZenohSettings};
use dyad_proto::keys::Topic;
use serde::Serialize;
use zenoh::bytes::Encoding;
use zenoh::key_expr::KeyExpr;

use crate::error::CliError;
use crate::format::{emit, emit_json};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// The recording (MCAP, as `--record` writes it).
    #[arg(value_name = "FILE.mcap")]
    file: PathBuf,
    /// Replay X times as fast as recorded (0.5: half speed); the spacing of the messages'
    /// log times is divided by X. Rates grow by X too: above a receiver's message budget
    /// (a coordinator's `budgets`) it drops them as `flooding`.
    #[arg(long, default_value_t = 1.0, value_name = "X")]
    speed: f64,
    /// Connect as a peer to the hub on tcp/127.0.0.1:P (where a coordinator or `dyad
    /// router` listens), without TLS. Ignored with --config.
    #[arg(long, default_value_t = dyad_bus::DEFAULT_PORT, value_name = "P")]
    port: u16,
    /// The bus to publish on instead: a Zenoh file (`.json5`, e.g. a role's file of
    /// `dyad certs init`) or a TOML file with a `[zenoh]` table as the services take. In
    /// the secure mode the access control admits only the puts its identity may make
    /// (the simulator its status, a partner its own state, the coordinator gains and the
    /// team status): receivers drop the others without telling the sender, so a whole
    /// run replays only onto an insecure bus — a test bus of your own.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Publish only the topics this key expression includes (repeatable; e.g.
    /// 'dyad/*/partner/*/state' and 'dyad/sim/**' to feed a coordinator under test
    /// without the recorded coordinator's own commands and status).
    #[arg(long, value_name = "KEYEXPR")]
    only: Vec<String>,
    /// Leave out the topics this key expression includes (repeatable; after --only).
    #[arg(long, value_name = "KEYEXPR")]
    skip: Vec<String>,
    /// Wait up to S seconds for a subscriber of some replayed topic before the first
    /// message (0: start at once).
    #[arg(long, default_value_t = 10.0, value_name = "S")]
    wait: f64,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
}

/// What a replay published.
#[derive(Debug, Serialize)]
struct ReplaySummary {
    file: String,
    /// Messages published.
    messages: u64,
    /// Per topic.
    topics: BTreeMap<String, u64>,
    /// Messages of the recording not published (not a dyad key, or filtered out).
    skipped: u64,
    /// First to last replayed log time (s, as recorded).
    recorded_s: f64,
    /// From the first put to the last (s, wall clock).
    wall_s: f64,
    speed: f64,
    /// The recording ended mid-file (a crashed recorder): what was readable was replayed.
    truncated: bool,
    /// Stopped by Ctrl-C or SIGTERM before the end.
    interrupted: bool,
}

/// One message to publish: index of its topic's publisher, log time, payload.
struct Planned<'a> {
    topic: usize,
    log_time: u64,
    data: std::borrow::Cow<'a, [u8]>,
}

fn settings(args: &Args) -> Result<ZenohSettings, CliError> {
    let Some(path) = &args.config else {
        return Ok(ZenohSettings {
            listen: vec![],
            ..ZenohSettings::connect_to(args.port)
        });
    };
    if path.extension().is_some_and(|e| e == "toml") {
        #[derive(serde::Deserialize)]
        struct Toml {
            zenoh: ZenohSettings,
        }
        let text = std::fs::read_to_string(path)
            .map_err(|e| CliError::input(format!("{}: {e}", path.display())))?;
        let parsed: Toml = toml::from_str(&text)
            .map_err(|e| CliError::input(format!("{}: {e}", path.display())))?;
        return Ok(parsed.zenoh);
    }
    Ok(ZenohSettings {
        config_file: Some(path.clone()),
        ..ZenohSettings::default()
    })
}

fn key_exprs(what: &str, exprs: &[String]) -> Result<Vec<KeyExpr<'static>>, CliError> {
    exprs
        .iter()
        .map(|e| {
            KeyExpr::try_from(e.clone())
                .map_err(|err| CliError::input(format!("{what} {e:?}: {err}")))
        })
        .collect()
}

/// Whether `topic` is replayed: a dyad key, included by some `--only` (if any), by no
/// `--skip`.
fn selected(topic: &str, only: &[KeyExpr<'_>], skip: &[KeyExpr<'_>]) -> bool {
    if Topic::parse(topic).is_err() {
        return false;
    }
    let Ok(key) = KeyExpr::try_from(topic) else {
        return false;
    };
    (only.is_empty() || only.iter().any(|o| o.includes(&key)))
        && !skip.iter().any(|s| s.includes(&key))
}

/// The recording's messages in log-time order, and whether it ended mid-file.
fn read<'a>(path: &Path, bytes: &'a [u8]) -> Result<(Vec<mcap::Message<'a>>, bool), CliError> {
    let stream = mcap::MessageStream::new(bytes)
        .map_err(|e| CliError::input(format!("{}: not an MCAP file: {e}", path.display())))?;
    let mut messages = Vec::new();
    let mut truncated = false;
    for m in stream {
        match m {
            Ok(m) => messages.push(m),
            Err(e) => {
                eprintln!(
                    "dyad replay: warning: {} ends unreadably after {} messages ({e}); replaying those",
                    path.display(),
                    messages.len()
                );
                truncated = true;
                break;
            }
        }
    }
    messages.sort_by_key(|m| m.log_time);
    Ok((messages, truncated))
}

pub fn run(args: Args) -> Result<(), CliError> {
    if !(args.speed.is_finite() && args.speed > 0.0) {
        return Err(CliError::input(format!(
            "--speed {} must be a positive number",
            args.speed
        )));
    }
    if !(args.wait.is_finite() && args.wait >= 0.0) {
        return Err(CliError::input(format!("--wait {} must be ≥ 0", args.wait)));
    }
    super::services::init_logs_at("warn");
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|e| CliError::input(format!("cannot start the runtime: {e}")))?;
    let summary = rt.block_on(replay(&args))?;
    if args.json {
        emit_json(&summary)?;
    } else {
        emit(&format!(
            "replayed {} messages on {} topics ({} skipped): {:.2} s recorded in {:.2} s at speed {}{}{}",
            summary.messages,
            summary.topics.len(),
            summary.skipped,
            summary.recorded_s,
            summary.wall_s,
            summary.speed,
            if summary.truncated {
                ", the recording truncated"
            } else {
                ""
            },
            if summary.interrupted {
                ", interrupted"
            } else {
                ""
            },
        ));
    }
    Ok(())
}

async fn replay(args: &Args) -> Result<ReplaySummary, CliError> {
    let only = key_exprs("--only", &args.only)?;
    let skip = key_exprs("--skip", &args.skip)?;
    let bytes = std::fs::read(&args.file)
        .map_err(|e| CliError::input(format!("{}: {e}", args.file.display())))?;
    let (messages, truncated) = read(&args.file, &bytes)?;
    let settings = settings(args)?;
    let session = dyad_bus::open(&settings)
        .await
        .map_err(|e| CliError::input(format!("dyad replay: {e}")))?;
    let (topics, plan, skipped) = plan_messages(messages, &only, &skip);
    let publishers = declare_publishers(&session, &topics).await?;
    wait_for_subscribers(&publishers, Duration::from_secs_f64(args.wait)).await;
    let mut summary = ReplaySummary {
        file: args.file.display().to_string(),
        messages: 0,
        topics: BTreeMap::new(),
        skipped,
        recorded_s: match (plan.first(), plan.last()) {
            (Some(a), Some(b)) => b.log_time.saturating_sub(a.log_time) as f64 * 1e-9,
            _ => 0.0,
        },
        wall_s: 0.0,
        speed: args.speed,
        truncated,
        interrupted: false,
    };
    let t0 = plan.first().map_or(0, |p| p.log_time);
    let start = tokio::time::Instant::now();
    let wall = Instant::now();
    let mut progress = Instant::now();
    let stop = super::services::stop_requested();
    tokio::pin!(stop);
    for (n, m) in plan.iter().enumerate() {
        let offset = m.log_time.saturating_sub(t0) as f64 * 1e-9 / args.speed;
        tokio::select! {
            _ = tokio::time::sleep_until(start + Duration::from_secs_f64(offset)) => {}
            _ = &mut stop => {
                summary.interrupted = true;
                break;
            }
        }
        let topic = &topics[m.topic];
        publishers[m.topic]
            .put(m.data.to_vec())
            .await
            .map_err(|e| {
                CliError::input(format!(
                    "dyad replay: publishing on {topic:?} was refused after {n} messages: {e}"
                ))
            })?;
        summary.messages += 1;
        *summary.topics.entry(topic.clone()).or_default() += 1;
        if progress.elapsed() >= Duration::from_secs(1) {
            progress = Instant::now();
            eprintln!(
                "dyad replay: {}/{} messages, {:.1} s of {:.1} s recorded",
                n + 1,
                plan.len(),
                offset * args.speed,
                summary.recorded_s
            );
        }
    }
    summary.wall_s = wall.elapsed().as_secs_f64();
    // Let the last puts leave before the session goes.
    tokio::time::sleep(Duration::from_millis(200)).await;
    drop(publishers);
    dyad_bus::close(&session).await;
    Ok(summary)
}

/// The messages to replay, each with its topic's index, in the recording's order: the
/// selected topics, the plan, and how many messages were skipped.
fn plan_messages<'a>(
    messages: Vec<mcap::Message<'a>>,
    only: &[KeyExpr<'_>],
    skip: &[KeyExpr<'_>],
) -> (Vec<String>, Vec<Planned<'a>>, u64) {
    let mut topics: Vec<String> = Vec::new();
    let mut index: BTreeMap<String, Option<usize>> = BTreeMap::new();
    let mut plan = Vec::with_capacity(messages.len());
    let mut skipped = 0;
    for m in messages {
        let topic = &m.channel.topic;
        let slot = *index.entry(topic.clone()).or_insert_with(|| {
            selected(topic, only, skip).then(|| {
                topics.push(topic.clone());
                topics.len() - 1
            })
        });
        match slot {
            Some(topic) => plan.push(Planned {
                topic,
                log_time: m.log_time,
                data: m.data,
            }),
            None => skipped += 1,
        }
    }
    (topics, plan, skipped)
}

/// A publisher per topic, blocking rather than dropping, at the topic's priority.
async fn declare_publishers<'s>(
    session: &'s zenoh::Session,
    topics: &[String],
) -> Result<Vec<zenoh::pubsub::Publisher<'s>>, CliError> {
    let mut publishers = Vec::with_capacity(topics.len());
    for t in topics {
        let qos = Qos::for_key(t);
        let p = session
            .declare_publisher(t.clone())
            .encoding(Encoding::APPLICATION_JSON)
            // Block, never drop, whatever the topic's live class: a replay exists to
            // deliver the recording.
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .priority(qos.priority())
            .express(qos.express())
            .await
            .map_err(|e| {
                CliError::input(format!("dyad replay: declaring a publisher on {t:?}: {e}"))
            })?;
        publishers.push(p);
    }
    Ok(publishers)
}

/// Waits until some publisher has a subscriber, or `limit` passes (then warns).
async fn wait_for_subscribers(publishers: &[zenoh::pubsub::Publisher<'_>], limit: Duration) {
    if limit.is_zero() || publishers.is_empty() {
        return;
    }
    let deadline = Instant::now() + limit;
    loop {
        for p in publishers {
            if p.matching_status().await.is_ok_and(|s| s.matching()) {
                return;
            }
        }
        if Instant::now() >= deadline {
            eprintln!(
                "dyad replay: warning: no subscriber of any replayed topic within {limit:?}; publishing anyway"
            );
            return;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_dyad_keys_within_the_filters_are_replayed() {
        let none: Vec<KeyExpr> = vec![];
        assert!(selected("dyad/t/partner/left/state", &none, &none));
        assert!(!selected(
            "dyad-record/t/compensation_latency",
            &none,
            &none
        ));
        let only = key_exprs("--only", &["dyad/*/partner/*/state".into()]).unwrap();
        let skip = key_exprs("--skip", &["dyad/t/partner/right/**".into()]).unwrap();
        assert!(selected("dyad/t/partner/left/state", &only, &skip));
        assert!(!selected("dyad/t/partner/right/state", &only, &skip));
        assert!(!selected("dyad/t/team", &only, &none));
        assert!(key_exprs("--only", &["a//b".into()]).is_err());
    }
}
