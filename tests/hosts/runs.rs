//! One team run on the hosts: its configs (the shipped ones with the run's changes), its
//! cut, and what it left behind.

use super::*;

/// A shipped config with only the declared `from → to` swaps made (paths, and the
/// settings a run changes; a `to` of several lines adds settings after the line it keeps
/// or changes): checked line by line, every other line identical. Written to
/// `dir/<name>`.
pub(super) fn rewrite(shipped: &Path, dir: &Path, name: &str, swaps: &[(&str, &str)]) -> PathBuf {
    let text = std::fs::read_to_string(shipped).expect("a shipped config");
    let mut new = text.clone();
    for (from, to) in swaps {
        assert!(text.contains(from), "{} names no {from}", shipped.display());
        new = new.replace(from, to);
    }
    // Walk both: a line naming no `from` is copied as it is; one that does becomes the
    // lines its swaps make of it, and nothing else.
    let mut b = new.lines();
    for x in text.lines() {
        let mut want = x.to_string();
        if swaps.iter().any(|(from, _)| x.contains(from)) {
            for (from, to) in swaps {
                want = want.replace(from, to);
            }
        }
        for w in want.split('\n') {
            let y = b.next();
            assert_eq!(
                y,
                Some(w),
                "{}: {x:?} became {y:?}, not the declared {w:?}",
                shipped.display()
            );
        }
    }
    assert_eq!(b.next(), None, "{}: lines added", shipped.display());
    let path = dir.join(name);
    std::fs::write(&path, new).expect("write the config");
    path
}

/// A team run on the hosts: what it left behind.
pub(super) struct Run {
    pub(super) heard: Heard,
    pub(super) samples: Vec<(f64, [f64; 3])>,
    /// Per host cut: (link down, link up), UNIX s, and the sim time heard at the cut.
    pub(super) cuts: BTreeMap<&'static str, Cut>,
    /// The services' summary lines.
    pub(super) summaries: BTreeMap<&'static str, String>,
}

/// A link cut: down and up (UNIX s), and the latest sim time heard when it went down (s).
#[derive(Clone, Copy)]
pub(super) struct Cut {
    pub(super) down: f64,
    pub(super) up: f64,
    pub(super) sim: f64,
}

/// The configs of a run, in `dir`: the shipped ones with the paths rewritten (and the
/// simulator's `swaps`), the router's, the observer's.
pub(super) struct Configs {
    pub(super) router: PathBuf,
    pub(super) observer: PathBuf,
    pub(super) coordinator: PathBuf,
    pub(super) left: PathBuf,
    pub(super) right: PathBuf,
    pub(super) sim: PathBuf,
}

pub(super) fn path(p: &Path) -> String {
    p.to_str().expect("a UTF-8 path").to_string()
}

/// Starts the router, the observer, the coordinator, the agents and then the simulator
/// (with its trace in `dir/<tag>-trace.csv`) in their hosts; cuts each `(host, sim time,
/// for)` of `cuts` at the switch once the states heard reach that sim time; waits for
/// the run to end and stops everything.
pub(super) fn run(
    hosts: &mut Hosts,
    configs: &Configs,
    tag: &str,
    cuts_at: &[(&'static str, f64, Duration)],
) -> Run {
    let dyad = env!("CARGO_BIN_EXE_dyad");
    let trace_path = hosts.dir.join(format!("{tag}-trace.csv"));
    let heard_path = hosts.dir.join(format!("{tag}-observer.jsonl"));
    let name = |n: &str| format!("{tag}-{n}");
    hosts.start(
        "router",
        &name("router"),
        &[dyad, "router", "--config", &path(&configs.router)],
        &[],
    );
    let up = Instant::now();
    while !hosts.log(&name("router")).contains("router up") {
        assert!(
            up.elapsed() < Duration::from_secs(20),
            "the router did not start:\n{}",
            hosts.log(&name("router"))
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let exe = std::env::current_exe().expect("this test's binary");
    hosts.start(
        "observer",
        &name("observer"),
        &[
            exe.to_str().expect("UTF-8"),
            "observer_on_its_host",
            "--exact",
            "--ignored",
            "--nocapture",
        ],
        &[
            ("DYAD_HOSTS_OBSERVER", &path(&configs.observer)),
            ("DYAD_HOSTS_OUT", &path(&heard_path)),
        ],
    );
    for (host, role, config) in [
        ("coordinator", "coordinator", &configs.coordinator),
        ("left", "agent", &configs.left),
        ("right", "agent", &configs.right),
    ] {
        hosts.start(
            host,
            &name(host),
            &[dyad, role, "--config", &path(config)],
            &[],
        );
    }
    let mut tail = Tail::open(&heard_path);
    let mut lines = Vec::new();
    let ready = Instant::now();
    while !lines.iter().any(|l: &Value| l["k"] == "ready") {
        assert!(
            ready.elapsed() < Duration::from_secs(20),
            "the observer never connected:\n{}",
            hosts.log(&name("observer"))
        );
        lines.extend(tail.lines());
        std::thread::sleep(Duration::from_millis(50));
    }
    // The agents and the coordinator are the router's clients before the clock starts.
    std::thread::sleep(Duration::from_secs(1));
    hosts.start(
        "sim",
        &name("sim"),
        &[
            dyad,
            "sim",
            "--config",
            &path(&configs.sim),
            "--trace",
            &path(&trace_path),
        ],
        &[],
    );
    // Follow the sim time in the states heard; cut at the planned instants.
    let mut sim_time = 0.0_f64;
    let mut cuts = BTreeMap::new();
    let started = Instant::now();
    for &(host, at, cut_for) in cuts_at {
        while sim_time < at {
            assert!(
                started.elapsed() < Duration::from_secs(90),
                "{tag}: the run stalled at {sim_time} s:\n{}",
                hosts.log(&name("sim"))
            );
            for l in tail.lines() {
                if l["k"] == "state" {
                    sim_time = sim_time.max(l["stamp"].as_f64().unwrap_or(0.0));
                }
                lines.push(l);
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        hosts.link(host, false);
        let cut = dyad_proto::unix_now();
        std::thread::sleep(cut_for);
        hosts.link(host, true);
        let restored = dyad_proto::unix_now();
        println!(
            "{tag}: {host}'s link down at sim time {sim_time:.3} s for {:.3} s",
            restored - cut
        );
        cuts.insert(
            host,
            Cut {
                down: cut,
                up: restored,
                sim: sim_time,
            },
        );
    }
    let status = hosts
        .service(&name("sim"))
        .wait(Duration::from_secs(90))
        .expect("the simulator ends its run");
    // The agents stop once the joint states stopped; the others on request.
    for host in ["left", "right"] {
        hosts.service(&name(host)).wait(Duration::from_secs(10));
    }
    for host in ["coordinator", "observer", "router"] {
        hosts.service(&name(host)).stop(Duration::from_secs(3));
    }
    lines.extend(tail.lines());
    assert!(
        status.success(),
        "{tag}: the simulator failed:\n{}",
        hosts.log(&name("sim"))
    );
    let mut summaries = BTreeMap::new();
    for host in ["sim", "left", "right", "coordinator"] {
        let out = std::fs::read_to_string(hosts.dir.join(format!("{}.out", name(host))))
            .unwrap_or_default();
        println!("{tag}: {}", out.trim());
        summaries.insert(host, out);
    }
    hosts.services.clear();
    Run {
        heard: Heard::split(lines),
        samples: trace(&trace_path),
        cuts,
        summaries,
    }
}
