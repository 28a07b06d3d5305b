//! A restarted coordinator resumes without a jolt (and what it reads of the right arm's
//! gains).

use super::*;

/// The right arm's rotational gain about z (500 until compensated, ≈ 2.2e4 after), the
/// last one it published within `deadline`.
async fn right_kp(
    states: &mut dyad_bus::TypedSubscriber<dyad_proto::messages::PartnerState>,
    deadline: Duration,
) -> Option<f64> {
    let end = Instant::now() + deadline;
    let mut last = None;
    while Instant::now() < end {
        if let Ok(Some(s)) = tokio::time::timeout(Duration::from_millis(50), states.recv()).await
            && s.msg.header.sender == "right"
        {
            last = s.msg.kp.map(|k| k[5][5]);
        }
    }
    last
}

/// d. The coordinator is killed (SIGKILL) after it compensated, and restarted mid-run: the
/// agents hold their gains meanwhile, and the restarted coordinator (a new epoch)
/// resumes from what the partners publish without changing the compensated gains.
#[test]
fn a_restarted_coordinator_resumes_without_a_jolt() {
    let _serial = serial();
    use dyad_proto::messages::{PartnerState, TeamStatus};
    let rig = Rig::new("restart");
    let base = std::fs::read_to_string(scenario("two-pandas.toml")).expect("scenario");
    let scen = rig.write(
        "scenario.toml",
        base.replace("duration = 4.0", "duration = 10.0"),
    );
    let coord = rig.coordinator();
    let sim = rig.sim(&scen, false);
    let (left, right) = (rig.agent("left", &scen, ""), rig.agent("right", &scen, ""));
    let mut coordinator = spawn("coordinator", &coord);
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    rt.block_on(async {
        let (session, team) = rig.session().await;
        let counters = std::sync::Arc::new(dyad_proto::validate::RejectCounters::new());
        let mut states = dyad_bus::subscribe::<PartnerState>(
            &session,
            &dyad_proto::keys::all_partner_states(&team),
            counters.clone(),
        )
        .await
        .expect("subscribe");
        let mut statuses = dyad_bus::subscribe::<TeamStatus>(
            &session,
            &dyad_proto::keys::team_status(&team),
            counters,
        )
        .await
        .expect("subscribe");
        let _sim = spawn("sim", &sim);
        let _left = spawn("agent", &left);
        let _right = spawn("agent", &right);
        let mut compensated = None;
        let start = Instant::now();
        while start.elapsed() < Duration::from_secs(20) {
            // Compensated and settled: the planned ramp (long enough for the torque-rate
            // limit) has ended when two readings 200 ms apart agree.
            if let Some(k) = right_kp(&mut states, Duration::from_millis(200)).await
                && k > 1000.0
                && compensated.is_some_and(|c: f64| (c - k).abs() < 1e-9 * k)
            {
                break;
            }
            compensated = right_kp(&mut states, Duration::from_millis(200))
                .await
                .filter(|k| *k > 1000.0);
        }
        let compensated = compensated.expect("the right arm was compensated");
        // The first coordinator's epoch, from the statuses it published so far.
        let mut first_epoch = 0;
        while let Some(s) = statuses.try_recv() {
            first_epoch = s.msg.epoch;
        }
        coordinator.0.kill().expect("SIGKILL the coordinator");
        let _ = coordinator.0.wait();
        // Meanwhile the agents hold their gains.
        let held = right_kp(&mut states, Duration::from_millis(800))
            .await
            .expect("right keeps publishing");
        assert!(
            (held - compensated).abs() < 1e-9 * compensated,
            "{held} vs {compensated}"
        );
        let _again = spawn("coordinator", &coord);
        let end = Instant::now() + Duration::from_secs(10);
        // A status of the new epoch that has heard the partners again.
        let mut resumed = None;
        while Instant::now() < end {
            if let Ok(Some(s)) =
                tokio::time::timeout(Duration::from_millis(100), statuses.recv()).await
                && s.msg.epoch > first_epoch
                && s.msg.partners.iter().any(|p| p.id == "right")
            {
                resumed = Some(s.msg);
                break;
            }
        }
        let resumed = resumed.expect("the restarted coordinator publishes the team status");
        assert!(resumed.epoch > first_epoch);
        // After its grace period it plans from the published states: nothing jolts.
        let after = right_kp(&mut states, Duration::from_millis(1500))
            .await
            .expect("right keeps publishing");
        assert!(
            (after - compensated).abs() < 1e-6 * compensated,
            "{after} vs {compensated}"
        );
    });
}
