//! What dyad's async tests share (a dev-dependency only): tracing into the test output,
//! and waits that fail with what was awaited instead of hanging the suite.

use std::future::Future;
use std::time::Duration;

/// Routes `tracing` into the test's captured output, filtered by `RUST_LOG` or else
/// `default_filter` (e.g. `"warn"`). Later calls in the same process do nothing.
pub fn init_tracing(default_filter: &str) {
    let _ = tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default_filter)),
        )
        .with_test_writer()
        .try_init();
}

/// `f`'s output, or a panic naming `what` if it takes longer than `limit`.
pub async fn within<F: Future>(what: &str, limit: Duration, f: F) -> F::Output {
    tokio::time::timeout(limit, f)
        .await
        .unwrap_or_else(|_| panic!("timed out after {limit:?}: {what}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_wait_returns_in_time_and_panics_past_its_limit() {
        assert_eq!(
            within("a ready value", Duration::from_secs(1), async { 7 }).await,
            7
        );
        let late = tokio::spawn(within(
            "a value that never comes",
            Duration::from_millis(10),
            std::future::pending::<()>(),
        ))
        .await;
        let panic = late.expect_err("it panicked").into_panic();
        let msg = panic.downcast_ref::<String>().expect("a message");
        assert!(msg.contains("a value that never comes"), "{msg}");
    }
}
