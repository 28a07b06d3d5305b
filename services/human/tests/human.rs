//! The human service on real zenoh sessions (peer mode, loopback, multicast scouting off,
//! explicit endpoints on a free port): the test is the hub and plays the simulator's hand
//! wrench; the service's published estimate must follow the fatigue model exactly.

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use dyad_bus::{JsonPublisher, ZenohSettings, free_local_port, open};
use dyad_human::{HumanConfig, Source, run};
use dyad_proto::{HeaderSource, HumanWrench, Id, PartnerConfig, PartnerKind, PartnerState, keys};
use dyad_scenario::fatigue::Fatigue;
use dyad_scenario::file::{FatigueSpec, GainSpec};
use tokio::sync::watch;

const DEADLINE: Duration = Duration::from_secs(60);
const WAIT: Duration = Duration::from_secs(5);

async fn bounded<F: Future>(f: F) -> F::Output {
    dyad_testkit::within("the whole test", DEADLINE, f).await
}

async fn within<F: Future>(what: &str, f: F) -> F::Output {
    dyad_testkit::within(what, WAIT, f).await
}

fn id(s: &str) -> Id {
    Id::new(s).unwrap()
}

#[tokio::test(flavor = "multi_thread")]
async fn the_estimate_decays_as_the_fatigue_model_says() {
    dyad_testkit::init_tracing("info");
    bounded(async {
        let port = free_local_port().unwrap();
        let hub = open(&ZenohSettings::listen_on(port)).await.unwrap();
        let (team, world, alice) = (id("human-test"), id("w1"), id("alice"));
        let spec = FatigueSpec {
            decay: 0.5,
            recovery: 0.02,
            reference_force: 10.0,
            rest_force: 1.0,
            floor: 0.2,
            start: 0.0,
        };
        let config = HumanConfig {
            id: alice.to_string(),
            team: team.to_string(),
            world: world.to_string(),
            stiffness: Some(GainSpec::Diagonal(vec![400.0, 350.0, 300.0])),
            fatigue: Some(spec.clone()),
            source: Source::Model,
            noise: 0.0,
            seed: 3,
            state_rate: 100.0,
            zenoh: ZenohSettings {
                listen: vec![],
                ..ZenohSettings::connect_to(port)
            },
            ..HumanConfig::default()
        };
        let mut states = dyad_bus::subscribe::<PartnerState>(
            &hub,
            &keys::partner_state(&team, &alice),
            Arc::new(dyad_bus::RejectCounters::new()),
        )
        .await
        .unwrap();
        let (stop, rx) = watch::channel(false);
        let task = tokio::spawn(run(config, rx));

        let wrench: JsonPublisher<HumanWrench> =
            JsonPublisher::declare(&hub, keys::human_wrench(&world, &alice))
                .await
                .unwrap();
        assert!(
            wrench
                .wait_for_subscribers(Duration::from_secs(5))
                .await
                .unwrap(),
            "the human service subscribes to its hand wrench"
        );
        let partner_config: PartnerConfig = within(
            "the config reply",
            dyad_bus::get_json(
                &hub,
                &keys::query_partner_config(&team, &alice),
                Duration::from_secs(2),
            ),
        )
        .await
        .unwrap()
        .msg;
        assert_eq!(partner_config.kind, PartnerKind::Human);
        assert!(!partner_config.compensates);

        // 2 s of sim time at 100 Hz, a constant 10 N.
        let mut header = HeaderSource::new(id("sim"));
        let times: Vec<f64> = (0..=200).map(|k| k as f64 * 0.01).collect();
        for &t in &times {
            let msg = HumanWrench {
                header: header.next(t),
                human: alice.to_string(),
                sim_time: t,
                force: [0.0, 0.0, 10.0],
                grasp_point: [0.6, 0.3, 0.6],
                stiffness_truth: None,
            };
            wrench.put(&msg).await.unwrap();
            tokio::time::sleep(Duration::from_millis(1)).await;
        }

        // The model, stepped the same way (the force held over each interval).
        let mut fatigue = Fatigue::new(spec.clone());
        let mut expected = vec![1.0];
        for w in times.windows(2) {
            expected.push(fatigue.step(w[0], w[1] - w[0], 10.0));
        }
        let mut seen = 0;
        let mut last_stamp = -1.0;
        within("the last estimate", async {
            while last_stamp < 2.0 - 1e-9 {
                let s = states.recv().await.unwrap().msg;
                assert_eq!(s.kind, PartnerKind::Human);
                assert_eq!(s.grasp_point, [0.6, 0.3, 0.6]);
                let k = (s.header.stamp / 0.01).round() as usize;
                let fraction = expected[k];
                let est = s.stiffness_position.unwrap();
                let rested = s.nominal_stiffness_position.unwrap();
                assert_eq!(rested[0][0], 400.0);
                assert_eq!(rested[2][2], 300.0);
                for (i, r) in [400.0, 350.0, 300.0].iter().enumerate() {
                    let want = r * fraction;
                    assert!(
                        (est[i][i] - want).abs() <= 1e-12 * want,
                        "t = {}: k[{i}][{i}] = {} but the model says {want}",
                        s.header.stamp,
                        est[i][i]
                    );
                    assert_eq!(s.stiffness[i][i], est[i][i]);
                    assert_eq!(s.stiffness[i + 3][i + 3], 0.0);
                }
                // The closed form of a constant force: s = e^{−decay·t}.
                let closed = (-0.5 * s.header.stamp).exp();
                assert!((fraction - closed).abs() < 1e-9);
                seen += 1;
                last_stamp = s.header.stamp;
            }
        })
        .await;
        assert!(seen > 150, "most of the 201 estimates arrived ({seen})");
        assert!(expected[200] < 0.37 && expected[200] > 0.36);

        stop.send(true).unwrap();
        let summary = within("the service to stop", task).await.unwrap().unwrap();
        assert_eq!(summary.wrenches_received, 201);
        assert_eq!(summary.states_published, 201);
        assert!((summary.final_fraction - expected[200]).abs() < 1e-12);
        assert!(summary.rejected.is_empty());
    })
    .await;
}
