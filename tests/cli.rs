//! The `dyad` binary as a user runs it: JSON layouts, the physics it prints, and one-line
//! errors with exit code 2 for bad input.

use std::process::{Command, Output};

use serde_json::Value;

const REFERENCE: &str = include_str!("../crates/model/tests/data/panda_pinocchio.json");
const Q_REF: &str = "0,-0.3,0,-2.2,0,2.0,0.785";

fn dyad(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_dyad"))
        .args(args)
        .env("RUST_BACKTRACE", "1")
        .output()
        .expect("the dyad binary runs")
}

fn json_of(out: &Output) -> Value {
    assert!(
        out.status.success(),
        "dyad failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("stdout is JSON")
}

fn join(v: &Value) -> String {
    v.as_array()
        .expect("a list")
        .iter()
        .map(|x| format!("{}", x.as_f64().expect("a number")))
        .collect::<Vec<_>>()
        .join(",")
}

fn max_diff(a: &Value, b: &Value) -> f64 {
    match (a, b) {
        (Value::Array(x), Value::Array(y)) => {
            assert_eq!(x.len(), y.len());
            x.iter()
                .zip(y)
                .map(|(p, q)| max_diff(p, q))
                .fold(0.0, f64::max)
        }
        _ => (a.as_f64().expect("number") - b.as_f64().expect("number")).abs(),
    }
}

#[test]
fn model_json_reproduces_pinocchio_with_its_key_names() {
    let reference: Value = serde_json::from_str(REFERENCE).expect("reference JSON");
    for case in reference["cases"].as_array().expect("cases") {
        let q = format!("--q={}", join(&case["q"]));
        let v = format!("--v={}", join(&case["v"]));
        let tau = format!("--tau={}", join(&case["tau"]));
        let out = json_of(&dyad(&["model", &q, &v, &tau, "--json"]));
        for key in [
            "jacobian",
            "mass_matrix",
            "gravity_torque",
            "coriolis_centrifugal_torque",
            "bias_acceleration",
            "apparent_mass",
            "apparent_mass_position",
        ] {
            let d = max_diff(&out[key], &case[key]);
            assert!(d < 1e-9, "{key}: {d:e}");
        }
        let qdd = max_diff(&out["forward_dynamics_qdd"], &case["forward_dynamics_qdd"]);
        assert!(qdd < 1e-7, "forward_dynamics_qdd: {qdd:e}");
        assert!(max_diff(&out["pose"]["translation"], &case["pose"]["translation"]) < 1e-9);
        assert!(max_diff(&out["pose"]["rotation"], &case["pose"]["rotation"]) < 1e-9);
    }
}

#[test]
fn negative_numbers_work_with_and_without_equals() {
    let a = dyad(&["model", "--q=-1.2,-0.3,0,-2.2,0,2.0,0.785", "--json"]);
    let b = dyad(&["model", "--q", "-1.2,-0.3,0,-2.2,0,2.0,0.785", "--json"]);
    assert_eq!(json_of(&a), json_of(&b));
}

#[test]
fn quasi_static_compliance_is_the_inverse_gain() {
    // eq. (18): H = K_Px⁻¹ whatever the configuration.
    let out = json_of(&dyad(&[
        "predict",
        "--controller",
        "quasi-static",
        "--q",
        Q_REF,
        "--kp",
        "100,200,400,10,20,40",
        "--json",
    ]));
    let h = &out["compliance"];
    let gains = [100.0, 200.0, 400.0, 10.0, 20.0, 40.0];
    for (i, k) in gains.iter().enumerate() {
        for j in 0..6 {
            let want = if i == j { 1.0 / k } else { 0.0 };
            let got = h[i][j].as_f64().expect("number");
            assert!((got - want).abs() < 1e-9, "H[{i}][{j}] = {got}");
        }
    }
    // The unit wrench box's polytope: 64 vertices, extents ±1/k per axis.
    assert_eq!(
        out["polytope"]["vertices"].as_array().map(|v| v.len()),
        Some(64)
    );
    let ext = &out["polytope"]["extents"];
    assert!((ext[0][1].as_f64().unwrap() - 0.01).abs() < 1e-12);
}

#[test]
fn cartesian_prediction_scales_with_the_force_box_and_the_gain() {
    let at = |kp: &str, f: &str| {
        let min = format!("--force-min=-{f}");
        let max = format!("--force-max={f}");
        json_of(&dyad(&[
            "predict",
            "--controller",
            "cartesian",
            "--q",
            Q_REF,
            "--kp",
            kp,
            "--position-only",
            &min,
            &max,
            "--json",
        ]))["polytope"]["max_norm"]
            .as_f64()
            .expect("max_norm")
    };
    let base = at("500", "1");
    assert!(base > 1e-4 && base < 1e-2, "{base}");
    // Linear in the force, inverse in the gain (eq. 13).
    assert!((at("500", "20") / base - 20.0).abs() < 1e-9);
    assert!((at("250", "1") / base - 2.0).abs() < 1e-9);
}

#[test]
fn bad_input_is_one_line_and_exit_code_2() {
    for args in [
        vec!["model", "--q", "1,2"],
        vec!["model", "--q", "0,0,0,0,0,0,nan"],
        vec!["model", "--q", Q_REF, "--robot", "no/such/robot.toml"],
        vec![
            "predict",
            "--controller",
            "joint",
            "--q",
            Q_REF,
            "--kp",
            "-3",
        ],
        vec![
            "predict",
            "--controller",
            "cartesian",
            "--q",
            Q_REF,
            "--kp",
            "1,2",
        ],
        vec![
            "predict",
            "--controller",
            "cartesian",
            "--q",
            Q_REF,
            "--kp",
            "5",
            "--force-min",
            "2",
            "--force-max",
            "1",
        ],
        vec![
            "predict",
            "--controller",
            "magic",
            "--q",
            Q_REF,
            "--kp",
            "5",
        ],
    ] {
        let out = dyad(&args);
        assert_eq!(out.status.code(), Some(2), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !err.contains("panicked") && !err.contains("backtrace"),
            "{args:?}: {err}"
        );
        let first = err.lines().next().unwrap_or("");
        assert!(first.contains("error"), "{args:?}: {err}");
    }
}

#[test]
fn a_singular_configuration_is_an_error_not_nan() {
    // Fully stretched arm: the Jacobian loses rank.
    let out = dyad(&[
        "predict",
        "--controller",
        "cartesian",
        "--q",
        "0,0,0,0,0,0,0",
        "--kp",
        "500",
    ]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("singular"), "{err}");
}

#[test]
fn figure_one_is_drawn() {
    let path = std::env::temp_dir().join(format!("dyad-fig1-{}.svg", std::process::id()));
    let out = dyad(&["polytope", "--figure", path.to_str().expect("utf-8 path")]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let svg = std::fs::read_to_string(&path).expect("the figure exists");
    assert!(svg.starts_with("<svg"));
    for label in [
        "joint computed torque",
        "Cartesian computed torque",
        "quasi-static",
    ] {
        assert!(svg.contains(label), "{label}");
    }
    let _ = std::fs::remove_file(path);
}

#[test]
fn simulate_reaches_eq_13_at_the_final_configuration() {
    let out = json_of(&dyad(&[
        "simulate",
        "--q",
        Q_REF,
        "--controller",
        "cartesian",
        "--kp",
        "500",
        "--force",
        "20,0,-10",
        "--duration",
        "3",
        "--json",
    ]));
    let get = |k: &str| -> Vec<f64> {
        out[k]
            .as_array()
            .expect(k)
            .iter()
            .map(|x| x.as_f64().expect("number"))
            .collect()
    };
    let sim = get("deviation_simulated");
    let dist = |a: &[f64], b: &[f64]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).powi(2))
            .sum::<f64>()
            .sqrt()
    };
    assert!(
        sim.iter().map(|x| x * x).sum::<f64>().sqrt() > 1e-3,
        "it moved: {sim:?}"
    );
    // Λ at the final configuration makes eq. (13) exact; the exact static solve too.
    assert!(dist(&get("deviation_predicted_actual"), &sim) < 1e-8);
    assert!(dist(&get("deviation_predicted_exact"), &sim) < 1e-8);
    // At the start configuration the linear model is off by a fraction of a millimetre.
    assert!(dist(&get("deviation_predicted_nominal"), &sim) > 1e-5);
}

#[test]
fn validate_prints_the_paper_table() {
    let out = json_of(&dyad(&[
        "validate",
        "--configs",
        "6",
        "--seed",
        "3",
        "--json",
    ]));
    assert!(out["kept"].as_u64().expect("kept") >= 1);
    for key in ["median", "iqr", "p5", "p95"] {
        assert!(
            out["nominal"][key].is_number() && out["actual"][key].is_number(),
            "{key}"
        );
    }
    // docs/reference-scenario.md §Numbers to beat: at the current configuration the median
    // error is ≤ 0.01 µm.
    assert!(out["actual"]["median"].as_f64().expect("median").abs() < 1e-8);
    assert_eq!(
        out["actual"]["per_axis"]["x"]["count"],
        out["actual"]["per_axis"]["z"]["count"]
    );
}

#[test]
fn scenario_run_reports_phases() {
    let file = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/scenarios/gain-pairs/two-pandas-500-250.toml"
    );
    let out = json_of(&dyad(&["scenario", "run", file, "--json", "--no-trace"]));
    let phases = out["phases"].as_array().expect("phases");
    assert_eq!(phases.len(), 2);
    assert_eq!(phases[1]["from"], 0.3);
    for key in ["deviation", "predicted", "predicted_paper", "gains"] {
        assert!(!phases[1][key].is_null(), "{key}");
    }
    assert_eq!(phases[1]["gains"]["right"][0][0], 250.0);
    let bad = dyad(&["scenario", "run", "no/such/file.toml"]);
    assert_eq!(bad.status.code(), Some(2));
}

/// Whether this process may ask for SCHED_FIFO at `priority`: CAP_SYS_NICE (bit 23 of
/// the effective capabilities) or an RLIMIT_RTPRIO that high (sched(7)).
fn may_run_realtime(priority: u64) -> bool {
    let mut limit = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit(2) fills the rlimit we own.
    let rc = unsafe { libc::getrlimit(libc::RLIMIT_RTPRIO, &mut limit) };
    if rc == 0 && limit.rlim_cur >= priority {
        return true;
    }
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("CapEff:"))
                .and_then(|v| u64::from_str_radix(v.trim(), 16).ok())
        })
        .is_some_and(|caps| caps & (1 << 23) != 0)
}

/// `--realtime-priority` puts every thread of a service under SCHED_FIFO at that
/// priority — the runtime's, Zenoh's, the logger's — or, where the user may not, the
/// service refuses to start and says what it needs; 0 and 100 are refused before
/// anything starts.
#[test]
fn a_service_at_realtime_priority_runs_every_thread_under_sched_fifo() {
    use std::io::{BufRead, BufReader};
    let dir = std::env::temp_dir().join(format!("dyad-realtime-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("a temporary directory");
    let config = dir.join("router.toml");
    std::fs::write(
        &config,
        "[zenoh]\nmode = \"router\"\nlisten = [\"tcp/127.0.0.1:0\"]\n",
    )
    .expect("the router's config");
    let config = config.to_str().expect("UTF-8");

    for bad in ["0", "100"] {
        let out = dyad(&["router", "--config", config, "--realtime-priority", bad]);
        assert_eq!(out.status.code(), Some(2), "priority {bad} accepted");
        assert!(String::from_utf8_lossy(&out.stderr).contains("--realtime-priority"));
    }

    let mut child = Command::new(env!("CARGO_BIN_EXE_dyad"))
        .args(["router", "--config", config, "--realtime-priority", "7"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("the router starts");
    let stderr = child.stderr.take().expect("its stderr");
    let mut lines = BufReader::new(stderr).lines();
    if !may_run_realtime(7) {
        let status = child.wait().expect("the router ends");
        let log: Vec<String> = lines.map_while(Result::ok).collect();
        assert_eq!(status.code(), Some(2));
        assert!(
            log.iter()
                .any(|l| l.contains("cannot run at real-time priority 7")),
            "{log:?}"
        );
        return;
    }
    let up = lines
        .by_ref()
        .map_while(Result::ok)
        .any(|l| l.contains("router up"));
    let threads = dyad_testkit::thread_scheduling(child.id());
    let _ = child.kill();
    let _ = child.wait();
    let _ = std::fs::remove_dir_all(&dir);
    assert!(up, "the router did not come up");
    // The runtime's two workers, Zenoh's own runtimes and the main thread at least.
    assert!(threads.len() > 3, "{threads:?}");
    // SCHED_FIFO is policy 1 (sched.h).
    assert!(
        threads.iter().all(|(_, policy, p)| (*policy, *p) == (1, 7)),
        "{threads:?}"
    );
}

/// An agent whose robot is not there: a refused connection (nothing listens at its FCI
/// address, no retry) and an address that does not resolve are each one line naming the
/// robot, exit status 2, before any session opens.
#[test]
fn an_agent_without_its_robot_says_so_in_one_line() {
    let shipped = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/agents/left.toml"
    ))
    .expect("the shipped left agent");
    assert!(shipped.contains("address = \"127.0.0.2\""));
    let dir = std::env::temp_dir().join(format!("dyad-cli-robot-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("a temp dir");
    let closed = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").expect("a port");
        l.local_addr().expect("its address")
    };
    for (name, address, says) in [
        ("refused", closed.to_string(), "refused"),
        (
            "unresolved",
            "no-such-robot.invalid".to_string(),
            "no-such-robot.invalid",
        ),
    ] {
        let path = dir.join(format!("{name}.toml"));
        std::fs::write(
            &path,
            shipped
                .replace(
                    "address = \"127.0.0.2\"",
                    &format!("address = \"{address}\""),
                )
                .replace("clock = \"sim\"", "clock = \"sim\"\nconnect_timeout = 0.0"),
        )
        .expect("write the config");
        let out = dyad(&["agent", "--config", path.to_str().expect("UTF-8")]);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{name}: {stderr}");
        let last = stderr.lines().last().unwrap_or_default();
        assert!(
            last.starts_with("dyad: error:") && last.contains(says),
            "{name}: {last}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}
