//! An agent configured with a scenario reads its arms with `dyad_arm::ArmsFile`, not the
//! scenario: on every shipped scenario that view agrees with the scenario itself (robots,
//! events, control rate, gravity), so the list of sections it leaves to the world has not
//! fallen behind the scenario format; and it still refuses an unknown key.

use std::path::{Path, PathBuf};

use dyad_arm::ArmsFile;
use dyad_scenario::Scenario;

fn shipped() -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/scenarios");
    let mut files = Vec::new();
    for dir in [root.clone(), root.join("gain-pairs")] {
        files.extend(Scenario::files_in(&dir).expect("the scenario directory"));
    }
    files.sort();
    files
}

#[test]
fn an_agents_view_of_every_shipped_scenario_is_the_scenarios() {
    let files = shipped();
    assert!(files.len() >= 14, "{files:?}");
    for path in files {
        let scenario = Scenario::load(&path).expect("the scenario");
        let arms = ArmsFile::load(&path).expect("its arms");
        let f = &scenario.file;
        assert_eq!(arms.robots, f.robots, "{}", path.display());
        assert_eq!(arms.events, f.events, "{}", path.display());
        assert_eq!(arms.control_rate, f.control_rate, "{}", path.display());
        assert_eq!(arms.gravity, f.gravity, "{}", path.display());
        let setups = arms.setups().expect("the arms set up");
        assert_eq!(setups.len(), f.robots.len());
    }
}

#[test]
fn an_unknown_key_is_refused_by_both() {
    let dir = std::env::temp_dir().join(format!("dyad-arms-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("a scratch directory");
    let path = dir.join("typo.toml");
    std::fs::write(
        &path,
        "duration = 1.0\nrobts = []\n[[robots]]\nname = \"a\"\nq0 = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]\n",
    )
    .expect("the file");
    let arms = ArmsFile::load(&path).expect_err("a typo");
    assert!(arms.to_string().contains("robts"), "{arms}");
    let scenario = Scenario::load(&path).expect_err("a typo");
    assert!(scenario.to_string().contains("robts"), "{scenario}");
    let _ = std::fs::remove_dir_all(&dir);
}
