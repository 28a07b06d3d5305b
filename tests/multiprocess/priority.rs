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

/// Without `--realtime-priority` the simulator's stepping thread, the robot's side of
/// each link, asks for SCHED_FIFO at `ROBOT_SIDE_PRIORITY` (as franka-rs's control loop
/// takes 99 wherever it may), in real time and in lock-step alike, and its team side stays
/// ordinary; its config's `stepping_priority` chooses another (0: ordinary). Where this
/// process may not use SCHED_FIFO the simulator runs on at an ordinary priority, warned.
/// A priority SCHED_FIFO has not, or a `follow_team` the world would stall at, is one line
/// and exit 2.
#[test]
fn the_simulators_stepping_asks_for_sched_fifo() {
    let _serial = serial();
    let rig = Rig::new("stepping");
    let scen = scenario("two-pandas.toml");
    let real_time = rig.sim(&scen, true);
    let text = std::fs::read_to_string(&real_time).expect("sim config");
    // `lines` in place of the config's `lockstep = false`.
    let with = |name: &str, lines: &str| rig.write(name, text.replace("lockstep = false", lines));
    for (name, bad) in [
        ("beyond.toml", "lockstep = false\nstepping_priority = 120"),
        ("stalls.toml", "lockstep = true\nfollow_team = 0.01"),
    ] {
        let config = with(name, bad);
        let out = dyad()
            .args(["sim", "--config", &config])
            .output()
            .expect("dyad sim");
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{bad}: {err}");
        let key = bad.rsplit('\n').next().unwrap_or(bad);
        assert!(
            err.contains(&format!("{key} ")) && err.contains("must be") && err.lines().count() == 1,
            "{bad}: {err}"
        );
    }
    let lockstep = with("lockstep.toml", "lockstep = true");
    let ordinary = with("ordinary.toml", "lockstep = false\nstepping_priority = 0");
    let asked = with("asked.toml", "lockstep = true\nstepping_priority = 12");
    // Whether this process may use SCHED_FIFO (the simulator runs as the same user).
    let allowed = std::thread::spawn(|| {
        let param = libc::sched_param { sched_priority: 1 };
        // SAFETY: sched_setscheduler(2) on a probe thread of its own, which then ends.
        unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) == 0 }
    })
    .join()
    .expect("probe thread");
    let fifo = dyad_fci::ROBOT_SIDE_PRIORITY as u32;
    for (config, expected) in [
        (&real_time, (1, fifo)),
        (&lockstep, (1, fifo)),
        (&ordinary, (0, 0)),
        (&asked, (1, 12)),
    ] {
        let mut sim = KillOnDrop(
            dyad()
                .args(["sim", "--config", config])
                .stderr(Stdio::null())
                .spawn()
                .expect("dyad sim"),
        );
        // The stepping thread waits for its arms' agents, at the priority it asked for.
        let deadline = Instant::now() + Duration::from_secs(10);
        let threads = loop {
            assert!(
                sim.0.try_wait().expect("the simulator's status").is_none(),
                "dyad sim --config {config} ended"
            );
            let threads = dyad_testkit::thread_scheduling(sim.0.id());
            if threads.iter().any(|t| t.0 == "sim-stepping") || Instant::now() > deadline {
                break threads;
            }
            std::thread::sleep(Duration::from_millis(50));
        };
        println!("{config}: {threads:?}");
        let (stepping, team_side): (Vec<_>, Vec<_>) =
            threads.iter().partition(|t| t.0 == "sim-stepping");
        let expected = if allowed { expected } else { (0, 0) };
        assert!(
            stepping.len() == 1 && (stepping[0].1, stepping[0].2) == expected,
            "{config}: the stepping thread is not at {expected:?}: {threads:?}"
        );
        assert!(team_side.len() >= 3, "the team side: {threads:?}");
        assert!(
            team_side.iter().all(|t| (t.1, t.2) == (0, 0)),
            "{config}: the team side is not ordinary: {threads:?}"
        );
    }
}
