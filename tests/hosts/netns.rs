//! The hosts as Linux network namespaces: `ip`, the namespaces, links and bridge, the
//! services started in them, and their removal (stale ones included).

use super::*;

pub(super) fn ip(args: &[&str]) -> Result<String, String> {
    let out = Command::new("ip")
        .args(args)
        .stdin(Stdio::null())
        .output()
        .map_err(|e| format!("ip {}: {e}", args.join(" ")))?;
    if !out.status.success() {
        return Err(format!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        ));
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

/// Why this machine cannot run the test, if it cannot.
pub(super) fn unsupported() -> Option<String> {
    let uid = Command::new("id").arg("-u").output().ok()?;
    if String::from_utf8_lossy(&uid.stdout).trim() != "0" {
        return Some("not root: network namespaces need CAP_SYS_ADMIN".into());
    }
    ip(&["netns", "list"]).err()
}

/// Removes namespaces an earlier run of this test left behind (its pid gone).
pub(super) fn remove_stale() {
    let Ok(list) = ip(&["netns", "list"]) else {
        return;
    };
    for name in list.lines().filter_map(|l| l.split_whitespace().next()) {
        let pid = name
            .strip_prefix(SWITCH_PREFIX)
            .or_else(|| name.strip_prefix(HOST_PREFIX)?.split('-').next());
        let Some(pid) = pid.and_then(|p| p.parse::<u32>().ok()) else {
            continue;
        };
        if pid != std::process::id() && !Path::new(&format!("/proc/{pid}")).exists() {
            eprintln!("removing namespace {name} of an earlier run (pid {pid} gone)");
            let _ = ip(&["netns", "delete", name]);
            let _ = std::fs::remove_dir_all(format!("/etc/netns/{name}"));
        }
    }
}

/// A service started in a host's namespace; its output in `dir/<name>.{out,log}`.
pub(super) struct Service {
    name: String,
    child: Child,
}

impl Service {
    pub(super) fn pid(&self) -> String {
        self.child.id().to_string()
    }

    /// SIGTERM (a service prints its summary), then SIGKILL after `grace`.
    pub(super) fn stop(&mut self, grace: Duration) {
        if matches!(self.child.try_wait(), Ok(Some(_))) {
            return;
        }
        let _ = Command::new("kill").args(["-TERM", &self.pid()]).status();
        let end = Instant::now() + grace;
        while Instant::now() < end {
            if matches!(self.child.try_wait(), Ok(Some(_))) {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// Waits for it to exit on its own, up to `limit`.
    pub(super) fn wait(&mut self, limit: Duration) -> Option<std::process::ExitStatus> {
        let end = Instant::now() + limit;
        while Instant::now() < end {
            if let Ok(Some(s)) = self.child.try_wait() {
                return Some(s);
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        None
    }
}

/// The hosts: namespaces, links, `/etc/netns/<ns>/hosts`, the services. Dropped (even in
/// a panic), it stops the services and removes all of it.
pub(super) struct Hosts {
    pid: u32,
    pub(super) dir: PathBuf,
    pub(super) services: Vec<Service>,
    namespaces: Vec<String>,
}

impl Hosts {
    pub(super) fn ns(&self, host: &str) -> String {
        format!("{HOST_PREFIX}{}-{host}", self.pid)
    }

    pub(super) fn switch(&self) -> String {
        format!("{SWITCH_PREFIX}{}", self.pid)
    }

    /// The switch-side end of `host`'s link.
    pub(super) fn port(host: &str) -> String {
        format!("v-{host}")
    }

    pub(super) fn new(dir: PathBuf) -> Hosts {
        remove_stale();
        let mut h = Hosts {
            pid: std::process::id(),
            dir,
            services: Vec::new(),
            namespaces: Vec::new(),
        };
        let sw = h.switch();
        ip(&["netns", "add", &sw]).expect("the switch's namespace");
        h.namespaces.push(sw.clone());
        for args in [
            vec!["-n", &sw, "link", "set", "lo", "up"],
            vec!["-n", &sw, "link", "add", "br0", "type", "bridge"],
            vec!["-n", &sw, "link", "set", "br0", "up"],
        ] {
            ip(&args).expect("the bridge");
        }
        let mut hosts_file = String::from("127.0.0.1 localhost\n");
        for (host, addr) in HOSTS {
            hosts_file.push_str(&format!("{addr} {host}\n"));
        }
        for (host, addr) in HOSTS {
            let ns = h.ns(host);
            ip(&["netns", "add", &ns]).expect("a host's namespace");
            h.namespaces.push(ns.clone());
            let etc = PathBuf::from(format!("/etc/netns/{ns}"));
            std::fs::create_dir_all(&etc).expect("/etc/netns/<ns>");
            std::fs::write(etc.join("hosts"), &hosts_file).expect("its hosts file");
            let port = Hosts::port(host);
            let cidr = format!("{addr}/24");
            for args in [
                vec![
                    "-n", &sw, "link", "add", &port, "type", "veth", "peer", "name", "eth0",
                    "netns", &ns,
                ],
                vec!["-n", &sw, "link", "set", &port, "master", "br0", "up"],
                vec!["-n", &ns, "addr", "add", &cidr, "dev", "eth0"],
                vec!["-n", &ns, "link", "set", "eth0", "up"],
                vec!["-n", &ns, "link", "set", "lo", "up"],
            ] {
                ip(&args).unwrap_or_else(|e| panic!("{host}'s link: {e}"));
            }
        }
        // Each arm's robot link: a cable of its own between the arm's host and the
        // simulator's (a Franka's FCI link), never the switch — as compose.yaml's robot-left
        // and robot-right networks, at the addresses the shipped configs name.
        for (arm, net) in ROBOT_LINKS {
            let (arm_ns, sim_ns) = (h.ns(arm), h.ns("sim"));
            let sim_end = format!("robot-{arm}");
            let (sim_addr, arm_addr) = (format!("10.48.{net}.2/29"), format!("10.48.{net}.3/29"));
            for args in [
                vec![
                    "-n", &arm_ns, "link", "add", "robot", "type", "veth", "peer", "name",
                    &sim_end, "netns", &sim_ns,
                ],
                vec!["-n", &arm_ns, "addr", "add", &arm_addr, "dev", "robot"],
                vec!["-n", &arm_ns, "link", "set", "robot", "up"],
                vec!["-n", &sim_ns, "addr", "add", &sim_addr, "dev", &sim_end],
                vec!["-n", &sim_ns, "link", "set", &sim_end, "up"],
            ] {
                ip(&args).unwrap_or_else(|e| panic!("{arm}'s robot link: {e}"));
            }
        }
        h
    }

    /// Starts `argv` in `host`'s namespace as `name`.
    pub(super) fn start(&mut self, host: &str, name: &str, argv: &[&str], env: &[(&str, &str)]) {
        let out = std::fs::File::create(self.dir.join(format!("{name}.out"))).expect("out");
        let log = std::fs::File::create(self.dir.join(format!("{name}.log"))).expect("log");
        let child = Command::new("ip")
            .args(["netns", "exec", &self.ns(host)])
            .args(argv)
            .env("RUST_LOG", "info")
            .envs(env.iter().copied())
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(log)
            .spawn()
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        self.services.push(Service {
            name: name.into(),
            child,
        });
    }

    pub(super) fn service(&mut self, name: &str) -> &mut Service {
        self.services
            .iter_mut()
            .find(|s| s.name == name)
            .unwrap_or_else(|| panic!("no service {name}"))
    }

    /// Takes `host`'s link down or up at the switch (the cable pulled at the switch).
    pub(super) fn link(&self, host: &str, up: bool) {
        let port = Hosts::port(host);
        ip(&[
            "-n",
            &self.switch(),
            "link",
            "set",
            &port,
            if up { "up" } else { "down" },
        ])
        .expect("ip link set");
    }

    pub(super) fn log(&self, name: &str) -> String {
        std::fs::read_to_string(self.dir.join(format!("{name}.log"))).unwrap_or_default()
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        for s in self.services.iter_mut().rev() {
            s.stop(Duration::from_secs(2));
        }
        for ns in self.namespaces.iter().rev() {
            if let Err(e) = ip(&["netns", "delete", ns]) {
                eprintln!("{e}");
            }
            let _ = std::fs::remove_dir_all(format!("/etc/netns/{ns}"));
        }
    }
}
