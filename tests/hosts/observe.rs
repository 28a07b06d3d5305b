//! What the test reads back: files as they grow, the simulator's trace, and what the
//! observer host heard.

use super::*;

/// Reads the lines a file gains, as it grows.
pub(super) struct Tail {
    file: std::fs::File,
    pos: u64,
    partial: String,
}

impl Tail {
    pub(super) fn open(path: &Path) -> Tail {
        let end = Instant::now() + Duration::from_secs(20);
        loop {
            if let Ok(file) = std::fs::File::open(path) {
                return Tail {
                    file,
                    pos: 0,
                    partial: String::new(),
                };
            }
            assert!(Instant::now() < end, "{} never appeared", path.display());
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    pub(super) fn lines(&mut self) -> Vec<Value> {
        let mut buf = String::new();
        if self.file.seek(SeekFrom::Start(self.pos)).is_err()
            || self.file.read_to_string(&mut buf).is_err()
        {
            return Vec::new();
        }
        self.pos += buf.len() as u64;
        self.partial.push_str(&buf);
        let mut out = Vec::new();
        while let Some(i) = self.partial.find('\n') {
            let line: String = self.partial.drain(..=i).collect();
            if let Ok(v) = serde_json::from_str(line.trim()) {
                out.push(v);
            }
        }
        out
    }
}

/// The simulator's trace: (t, δ) (s, m).
pub(super) fn trace(path: &Path) -> Vec<(f64, [f64; 3])> {
    let file = std::fs::File::open(path).expect("the simulator's trace");
    BufReader::new(file)
        .lines()
        .skip(1)
        .map(|l| {
            let l = l.expect("a line");
            let x: Vec<f64> = l
                .split(',')
                .take(4)
                .map(|v| v.parse().expect("a number"))
                .collect();
            (x[0], [x[1], x[2], x[3]])
        })
        .collect()
}

pub(super) fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// What the observer heard, by kind, each with its arrival (`t`, UNIX s).
pub(super) struct Heard {
    pub(super) events: Vec<Value>,
    pub(super) states: Vec<Value>,
    pub(super) statuses: Vec<Value>,
    gains: Vec<Value>,
}

impl Heard {
    pub(super) fn split(lines: Vec<Value>) -> Heard {
        let of =
            |k: &str| -> Vec<Value> { lines.iter().filter(|l| l["k"] == k).cloned().collect() };
        Heard {
            events: of("event"),
            states: of("state"),
            statuses: of("status"),
            gains: of("gains"),
        }
    }

    /// The first alarm (`kind` "alarm" or "alarm_cleared") named `alarm` about `partner`
    /// heard in [from, to) (UNIX s).
    pub(super) fn alarm(
        &self,
        kind: &str,
        alarm: &str,
        partner: &str,
        from: f64,
        to: f64,
    ) -> Option<&Value> {
        self.events.iter().find(|e| {
            let t = e["t"].as_f64().unwrap_or(f64::NAN);
            e["kind"] == kind
                && e["data"]["alarm"] == alarm
                && e["partner"] == partner
                && t >= from
                && t < to
        })
    }

    /// `sender`'s K_Px[i][i] heard in [from, to) (UNIX s).
    pub(super) fn gains(&self, sender: &str, i: usize, from: f64, to: f64) -> Vec<f64> {
        self.states
            .iter()
            .filter(|s| s["sender"] == sender)
            .filter(|s| s["t"].as_f64().is_some_and(|t| t >= from && t < to))
            .filter_map(|s| s["kp"][i].as_f64())
            .collect()
    }

    /// `sender`'s K_Px diagonal in each state heard in [from, to) (UNIX s).
    pub(super) fn kp(&self, sender: &str, from: f64, to: f64) -> Vec<Vec<f64>> {
        self.states
            .iter()
            .filter(|s| s["sender"] == sender)
            .filter(|s| s["t"].as_f64().is_some_and(|t| t >= from && t < to))
            .filter_map(|s| {
                s["kp"]
                    .as_array()
                    .map(|k| k.iter().filter_map(Value::as_f64).collect())
            })
            .collect()
    }

    /// The K_Px diagonals commanded to `target` heard in [from, to) (UNIX s).
    pub(super) fn commands(&self, target: &str, from: f64, to: f64) -> Vec<Vec<f64>> {
        self.gains
            .iter()
            .filter(|g| g["target"] == target)
            .filter(|g| g["t"].as_f64().is_some_and(|t| t >= from && t < to))
            .filter_map(|g| {
                g["kp"]
                    .as_array()
                    .map(|k| k.iter().filter_map(Value::as_f64).collect())
            })
            .collect()
    }

    /// Compensation latencies (s) as a listener measures them: from the arrival of the
    /// state that caused a plan (the `compensation` event's `cause`) to that of the first
    /// state of a compensator that applied one of its commands.
    pub(super) fn compensation_latencies(&self) -> Vec<f64> {
        let arrival: BTreeMap<(String, u64), f64> = self
            .states
            .iter()
            .filter_map(|s| {
                Some((
                    (s["sender"].as_str()?.to_string(), s["seq"].as_u64()?),
                    s["t"].as_f64()?,
                ))
            })
            .collect();
        let mut out = Vec::new();
        for e in self.events.iter().filter(|e| e["kind"] == "compensation") {
            let d = &e["data"];
            let (Some(p), Some(seq), Some(epoch)) = (
                d["cause"]["partner"].as_str(),
                d["cause"]["seq"].as_u64(),
                d["epoch"].as_u64(),
            ) else {
                continue;
            };
            let ids: Vec<u64> = d["command_ids"]
                .as_array()
                .map(|a| a.iter().filter_map(Value::as_u64).collect())
                .unwrap_or_default();
            let Some(cause) = arrival.get(&(p.to_string(), seq)) else {
                continue;
            };
            let answered = self
                .states
                .iter()
                .filter(|s| {
                    s["applied"][0].as_u64() == Some(epoch)
                        && s["applied"][1].as_u64().is_some_and(|id| ids.contains(&id))
                })
                .filter_map(|s| s["t"].as_f64())
                .fold(f64::INFINITY, f64::min);
            if answered.is_finite() {
                out.push(answered - cause);
            }
        }
        out
    }
}
