//! What the loads do to the object: the one wrench the team model is predicted under, by
//! the offline runner and the demo alike.

use nalgebra::{Matrix3, Vector3, Vector6};

use crate::plant::Plant;

impl Plant {
    /// The object's weight, the point loads hung before `t` and the wrench steps active
    /// just before `t` (s), on the object at rest at (R_o, o) — R_o its rotation from the
    /// start (object axes are world axes at the start) — referred to o, world axes.
    pub fn load_wrench(&self, r_o: &Matrix3<f64>, o: &Vector3<f64>, t: f64) -> Vector6<f64> {
        let g = *self.gravity();
        let mut w = Vector6::zeros();
        let mut add = |point: Vector3<f64>, f: Vector3<f64>, m: Vector3<f64>| {
            let moment = m + (point - o).cross(&f);
            w += Vector6::new(f.x, f.y, f.z, moment.x, moment.y, moment.z);
        };
        if let Some(obj) = self.object() {
            let spec = obj.spec();
            if spec.mass > 0.0 {
                add(o + r_o * spec.com, g * spec.mass, Vector3::zeros());
            }
        }
        for l in self.loads().iter().filter(|l| l.at < t) {
            add(o + r_o * l.point, g * l.mass, Vector3::zeros());
        }
        for s in self
            .wrench_steps()
            .iter()
            .filter(|s| s.start < t && t <= s.end)
        {
            add(
                o + r_o * s.point,
                s.wrench.fixed_rows::<3>(0).into_owned(),
                s.wrench.fixed_rows::<3>(3).into_owned(),
            );
        }
        w
    }
}
