//! A human partner's stiffness as it tires and recovers (docs/paper-corrections.md
//! §Human partners): the simulator's true impedance and the human service's estimate
//! follow this same model.

use crate::file::FatigueSpec;

/// The fraction s ∈ [floor, 1] of the rested stiffness, integrated in time.
#[derive(Clone, Debug)]
pub struct Fatigue {
    spec: FatigueSpec,
    fraction: f64,
}

impl Fatigue {
    pub fn new(spec: FatigueSpec) -> Self {
        Self {
            spec,
            fraction: 1.0,
        }
    }

    /// Current fraction of the rested stiffness.
    pub fn fraction(&self) -> f64 {
        self.fraction
    }

    /// Advances by `dt` (s) at time `t` (s) while the hand carries `force` (N, magnitude):
    /// ṡ = −decay·(F/F_ref)·s under load, ṡ = recovery·(1 − s) at rest; exact for a
    /// constant force over the step (exponential update), so the step size does not matter.
    pub fn step(&mut self, t: f64, dt: f64, force: f64) -> f64 {
        let f = &self.spec;
        if t < f.start || dt <= 0.0 {
            return self.fraction;
        }
        if force > f.rest_force {
            let rate = f.decay * force / f.reference_force;
            self.fraction *= (-rate * dt).exp();
        } else {
            self.fraction = 1.0 - (1.0 - self.fraction) * (-f.recovery * dt).exp();
        }
        self.fraction = self.fraction.clamp(f.floor, 1.0);
        self.fraction
    }
}

/// The human service's estimate: [`Fatigue`] driven by sampled hand forces, each held
/// until the next sample (zero-order hold). The offline runner estimates with it too,
/// from the force at every control tick, as the service hears it from the simulator.
#[derive(Clone, Debug)]
pub struct FatigueEstimate {
    fatigue: Fatigue,
    /// The last sample's (time, force magnitude) (s, N).
    last: Option<(f64, f64)>,
}

impl FatigueEstimate {
    pub fn new(spec: FatigueSpec) -> Self {
        Self {
            fatigue: Fatigue::new(spec),
            last: None,
        }
    }

    /// The fraction at `t` (s), given the force `force` (N) measured at `t`: the model is
    /// stepped from the last sample to `t` with that sample's force. An older sample
    /// changes nothing.
    pub fn at(&mut self, t: f64, force: f64) -> f64 {
        if let Some((t0, f0)) = self.last
            && t > t0
        {
            self.fatigue.step(t0, t - t0, f0);
        }
        if self.last.is_none_or(|(t0, _)| t >= t0) {
            self.last = Some((t, force));
        }
        self.fatigue.fraction()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decays_under_load_and_recovers_at_rest() {
        let spec = FatigueSpec {
            decay: 0.1,
            recovery: 0.05,
            reference_force: 10.0,
            rest_force: 1.0,
            floor: 0.3,
            start: 0.0,
        };
        let mut f = Fatigue::new(spec);
        // 10 s at the reference force: s = e^{-1}.
        for k in 0..1000 {
            f.step(k as f64 * 0.01, 0.01, 10.0);
        }
        assert!((f.fraction() - (-1.0f64).exp()).abs() < 1e-12);
        // The floor holds.
        for k in 0..10000 {
            f.step(k as f64 * 0.01, 0.01, 50.0);
        }
        assert_eq!(f.fraction(), 0.3);
        // At rest: 1 − 0.7 e^{−0.05 t}.
        for k in 0..2000 {
            f.step(k as f64 * 0.01, 0.01, 0.0);
        }
        assert!((f.fraction() - (1.0 - 0.7 * (-1.0f64).exp())).abs() < 1e-12);
    }
}
