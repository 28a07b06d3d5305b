//! `--realtime-priority P`: each robot link's thread above its own process's team side.

use super::*;

/// Under `--realtime-priority 7` the simulator's stepping thread and an agent's control
/// thread run at 7 + `LINK_PRIORITY_BOOST` or above, the team side's threads (tokio's, Zenoh's) at
/// 7: equal SCHED_FIFO priorities do not preempt each other, so without the boost a
/// team-side thread busy with a slow reader's backlog could hold the core a tick waits
/// for. Where this process may not ask for SCHED_FIFO the services refuse to start (exit
/// 2, tests/cli.rs checks that) and there is nothing to look at.
#[test]
fn the_robot_links_run_above_their_team_side() {
    let _serial = serial();
    let rig = Rig::new("priority");
    let scen = scenario("two-pandas.toml");
    let coord = rig.coordinator();
    let sim = rig.sim(&scen, false);
    let left = rig.agent("left", &scen, "");
    let _coordinator = spawn("coordinator", &coord);
    let realtime = |role: &str, config: &str| {
        KillOnDrop(
            dyad()
                .args([role, "--config", config, "--realtime-priority", "7"])
                .stderr(Stdio::null())
                .spawn()
                .unwrap_or_else(|e| panic!("dyad {role}: {e}")),
        )
    };
    let mut sim = realtime("sim", &sim);
    let mut agent = realtime("agent", &left);
    std::thread::sleep(Duration::from_secs(2));
    let boosted = 7 + dyad_fci::LINK_PRIORITY_BOOST as u32;
    for (role, child, link) in [
        ("sim", &mut sim, "sim-stepping"),
        ("agent", &mut agent, "control-left"),
    ] {
        if let Some(status) = child.0.try_wait().expect("the service's status") {
            assert_eq!(status.code(), Some(2), "dyad {role} ended with {status}");
            println!("dyad {role} may not run under SCHED_FIFO here: nothing to check");
            return;
        }
        let threads = dyad_testkit::thread_scheduling(child.0.id());
        println!("dyad {role}: {threads:?}");
        // SCHED_FIFO is policy 1. franka-rs, as libfranka, may raise its control thread
        // further, to the highest priority, once it controls.
        let (links, team_side): (Vec<_>, Vec<_>) = threads.iter().partition(|t| t.0 == link);
        assert!(
            !links.is_empty() && links.iter().all(|t| t.1 == 1 && t.2 >= boosted),
            "{role}'s {link} is not at {boosted} or above: {threads:?}"
        );
        assert!(team_side.len() >= 3, "{role}'s team side: {threads:?}");
        assert!(
            team_side.iter().all(|t| (t.1, t.2) == (1, 7)),
            "{role}'s team side: {threads:?}"
        );
    }
}
