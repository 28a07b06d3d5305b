//! A team of processes on one loopback hub: their configs, a session to watch them, and
//! their end.

/// Configs for a team of processes on one loopback hub.
pub(super) struct Rig {
    dir: std::path::PathBuf,
    port: u16,
    /// Team and world name of this system.
    name: String,
    /// Where the simulator serves each arm over the FCI (`host:port`, free ports).
    arms: Vec<(&'static str, String)>,
}

impl Rig {
    pub(super) fn new(tag: &str) -> Rig {
        let dir = std::env::temp_dir().join(format!("dyad-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let arms = ["left", "right"]
            .into_iter()
            .map(|arm| {
                let port = dyad_bus::free_local_port().expect("a free FCI port");
                (arm, format!("127.0.0.1:{port}"))
            })
            .collect();
        Rig {
            dir,
            port: dyad_bus::free_local_port().expect("a free port"),
            name: tag.to_string(),
            arms,
        }
    }

    /// A session of this test on the rig's hub, and the rig's team.
    pub(super) async fn session(&self) -> (dyad_bus::Session, dyad_proto::keys::Id) {
        let session = dyad_bus::open(&dyad_bus::ZenohSettings::connect_to(self.port))
            .await
            .expect("session");
        (
            session,
            dyad_proto::keys::Id::team(self.name.clone()).expect("team"),
        )
    }

    fn zenoh(&self, hub: bool) -> String {
        let port = self.port;
        if hub {
            format!(
                "[zenoh]\nmode = \"peer\"\nlisten = [\"tcp/127.0.0.1:{port}\"]\nconnect = []\nmulticast_scouting = false\n"
            )
        } else {
            format!(
                "[zenoh]\nmode = \"peer\"\nlisten = [\"tcp/127.0.0.1:0\"]\nconnect = [\"tcp/127.0.0.1:{port}\"]\nmulticast_scouting = false\n"
            )
        }
    }

    /// The coordinator's config; it is the hub.
    /// The coordinator's config: like the shipped config/coordinator/two-pandas.toml, it
    /// names the partners to hear before its first plan. Without them, a restarted
    /// coordinator whose grace ends before one arm's link is up (seen here: 2.2 s under
    /// load) plans for the arms it has heard and relaxes the other's compensation.
    pub(super) fn coordinator(&self) -> String {
        self.write(
            "coordinator.toml",
            format!(
                "team = \"{}\"\nexpected_partners = [\"left\", \"right\"]\n{}",
                self.name,
                self.zenoh(true)
            ),
        )
    }

    /// The simulator's config for scenario file `scen`, in real time, each arm served at
    /// its FCI address.
    pub(super) fn sim(&self, scen: &str, hub: bool) -> String {
        let n = &self.name;
        let arms: String = self
            .arms
            .iter()
            .map(|(arm, at)| format!("[arms.{arm}]\nlisten = \"{at}\"\nclient = \"127.0.0.1\"\n"))
            .collect();
        self.write(
            "sim.toml",
            format!(
                "scenario = \"{scen}\"\nworld = \"{n}\"\nteam = \"{n}\"\nlockstep = false\n{arms}{}",
                self.zenoh(hub)
            ),
        )
    }

    /// The `[robot]` table of arm `id`: the simulator's arm at its FCI address.
    pub(super) fn robot(&self, id: &str) -> String {
        let at = &self
            .arms
            .iter()
            .find(|(arm, _)| *arm == id)
            .unwrap_or_else(|| panic!("no FCI address for {id}"))
            .1;
        format!(
            "[robot]\naddress = \"{at}\"\nrealtime = \"ignore\"\nmodel = \"file\"\nclock = \"sim\"\n"
        )
    }

    /// An agent's config for the scenario robot `id`, with `extra` TOML (an envelope).
    /// Its safe hold is off unless `extra` sets it: the simulator steps in wall-clock time
    /// on a shared host, which misses ticks a real-time control PC would not
    /// (docs/decisions.md §Deadlines and the safe hold).
    pub(super) fn agent(&self, id: &str, scen: &str, extra: &str) -> String {
        let n = &self.name;
        let hold = if extra.contains("safe_hold") {
            ""
        } else {
            "safe_hold = false\n"
        };
        self.write(
            &format!("{id}.toml"),
            format!(
                "id = \"{id}\"\nteam = \"{n}\"\nworld = \"{n}\"\nscenario = \"{scen}\"\n{hold}{extra}\n{}{}",
                self.robot(id),
                self.zenoh(false)
            ),
        )
    }

    /// Where file `name` of this rig goes.
    pub(super) fn path(&self, name: &str) -> std::path::PathBuf {
        self.dir.join(name)
    }

    pub(super) fn write(&self, name: &str, text: String) -> String {
        let p = self.dir.join(name);
        std::fs::write(&p, text).expect("write config");
        p.display().to_string()
    }
}

impl Drop for Rig {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}
