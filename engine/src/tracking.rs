//! Following the head across a session's navigators, and predicting where it
//! will be when the slice is acquired.
//!
//! A constant-velocity error-state Kalman filter on SE(3). The state is the
//! head pose (R, t) with a world-frame angular velocity ω (rad/s) and a
//! linear velocity v (mm/s); the error state is 12-dimensional, the rotation
//! error a left perturbation R_true = exp(δθ) R. Each accepted estimate is a
//! measurement of (R, t) whose noise grows as its confidence falls; an
//! estimate whose innovation fails the Mahalanobis gate is not applied, so
//! one outlier cannot drag the track. Between navigators the filter coasts
//! on its velocity, which is frozen once no estimate has been applied for
//! `max_coast_s`, and capped, so a long outage never extrapolates far.

use e3pose_core::Pose;
use e3pose_core::metrics::rotation_error;
use e3pose_core::nalgebra::{Rotation3, SMatrix, SVector, Vector3};
use serde::Deserialize;

type Mat12 = SMatrix<f64, 12, 12>;
type Mat6 = SMatrix<f64, 6, 6>;
type Vec6 = SVector<f64, 6>;

/// How the server follows and predicts the head (`[tracking]` in the config).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrackingConfig {
    /// Filter the estimates across the session by default (off: each reply
    /// follows its own navigator's estimate, as the safety table decides;
    /// a session can still ask for tracking in its options).
    pub enabled: bool,
    /// Prescribe for the slice's acquisition time: the navigator time plus
    /// `slice_delay_s`, extrapolated on the tracked velocity.
    pub predict: bool,
    pub slice_delay_s: f64,
    /// Measurement noise (1 σ) of a fully confident estimate.
    pub measurement_rotation_deg: f64,
    pub measurement_translation_mm: f64,
    /// White-noise acceleration densities of the constant-velocity model,
    /// (deg/s)²/s and (mm/s)²/s: how fast the head's velocity may change.
    pub process_rotation: f64,
    pub process_translation: f64,
    /// Mahalanobis gate on the 6-dimensional innovation (χ², 6 dof; 22.5 is
    /// its 99.9% point).
    pub gate_chi2: f64,
    /// This many gated estimates in a row that agree with each other restart
    /// the track on the latest (the head really moved).
    pub restart_after_rejections: u32,
    /// Stop extrapolating on the velocity after this long without an applied
    /// estimate, s.
    pub max_coast_s: f64,
    /// Velocities are capped here before any extrapolation.
    pub max_angular_speed_deg_s: f64,
    pub max_linear_speed_mm_s: f64,
}

impl Default for TrackingConfig {
    fn default() -> Self {
        Self {
            // Opt-in until the closed-loop study says otherwise
            // (docs/study/tracking/): a session asks for it, or the config.
            enabled: false,
            predict: true,
            slice_delay_s: 1.0,
            measurement_rotation_deg: 6.0,
            measurement_translation_mm: 2.0,
            process_rotation: 25.0,
            process_translation: 4.0,
            gate_chi2: 22.5,
            restart_after_rejections: 2,
            max_coast_s: 6.0,
            max_angular_speed_deg_s: 30.0,
            max_linear_speed_mm_s: 15.0,
        }
    }
}

impl TrackingConfig {
    /// What is wrong with the settings, if anything.
    pub fn problems(&self) -> Vec<String> {
        let mut why = Vec::new();
        let positive = [
            ("measurement_rotation_deg", self.measurement_rotation_deg),
            (
                "measurement_translation_mm",
                self.measurement_translation_mm,
            ),
            ("process_rotation", self.process_rotation),
            ("process_translation", self.process_translation),
            ("gate_chi2", self.gate_chi2),
            ("max_coast_s", self.max_coast_s),
            ("max_angular_speed_deg_s", self.max_angular_speed_deg_s),
            ("max_linear_speed_mm_s", self.max_linear_speed_mm_s),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                why.push(format!("tracking.{name} = {v} must be a positive number"));
            }
        }
        if !(self.slice_delay_s.is_finite() && (0.0..=10.0).contains(&self.slice_delay_s)) {
            why.push(format!(
                "tracking.slice_delay_s = {} must lie in 0..10 s",
                self.slice_delay_s
            ));
        }
        why
    }
}

/// What became of one measurement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Applied {
    /// The first estimate (or a restart): the track begins here.
    Started,
    /// Passed the gate and moved the track; `distance2` is its Mahalanobis distance².
    Updated { distance2: f64 },
    /// Failed the gate: not applied.
    Gated { distance2: f64 },
    /// Agreed with the gated estimates just before it (whether or not it
    /// passed the gate itself), enough of them in a row to be the head: the
    /// track restarted on it.
    Restarted { distance2: f64 },
}

/// One session's track.
#[derive(Debug, Clone)]
pub struct Tracker {
    config: TrackingConfig,
    state: Option<State>,
    /// Gated measurements since the last applied one.
    rejected: Vec<Pose>,
}

#[derive(Debug, Clone)]
struct State {
    time_s: f64,
    /// Time of the last applied measurement.
    updated_s: f64,
    rotation: Rotation3<f64>,
    translation: Vector3<f64>,
    angular_velocity: Vector3<f64>,
    linear_velocity: Vector3<f64>,
    covariance: Mat12,
}

impl Tracker {
    pub fn new(config: TrackingConfig) -> Self {
        Self {
            config,
            state: None,
            rejected: Vec::new(),
        }
    }

    pub fn config(&self) -> &TrackingConfig {
        &self.config
    }

    /// Forgets the track (the next measurement starts it again).
    pub fn reset(&mut self) {
        self.state = None;
        self.rejected.clear();
    }

    /// Applies the estimate `pose` of a navigator acquired at `time_s`.
    /// `noise_scale` ≥ 1 widens its measurement noise (a less confident
    /// estimate counts for less).
    pub fn measure(&mut self, time_s: f64, pose: &Pose, noise_scale: f64) -> Applied {
        let scale = if noise_scale.is_finite() {
            noise_scale.max(1.0)
        } else {
            1.0
        };
        let Some(mut state) = self.state.take() else {
            self.start(time_s, pose);
            return Applied::Started;
        };
        state.propagate_to(time_s, &self.config);
        let r_rot = self.config.measurement_rotation_deg.to_radians() * scale;
        let r_trans = self.config.measurement_translation_mm * scale;
        let innovation = Vec6::from_iterator(
            (pose.rotation * state.rotation.inverse())
                .scaled_axis()
                .iter()
                .copied()
                .chain((pose.translation - state.translation).iter().copied()),
        );
        let mut s: Mat6 = state.covariance.fixed_view::<6, 6>(0, 0).into_owned();
        for i in 0..3 {
            s[(i, i)] += r_rot * r_rot;
            s[(i + 3, i + 3)] += r_trans * r_trans;
        }
        let Some(s_inv) = s.try_inverse() else {
            // A degenerate covariance cannot judge anything: start afresh.
            self.start(time_s, pose);
            return Applied::Started;
        };
        let distance2 = (innovation.transpose() * s_inv * innovation)[(0, 0)];
        let agrees = self.rejected.last().is_some_and(|prev| {
            rotation_error(&prev.rotation, &pose.rotation) < 3.0 * r_rot.max(10f64.to_radians())
                && (prev.translation - pose.translation).norm() < 3.0 * r_trans.max(5.0)
        });
        let gated = distance2 > self.config.gate_chi2;
        if gated || agrees {
            // A gated estimate, or one that agrees with the gated ones before
            // it (the track's covariance grew while they were set aside):
            // enough of them in a row are the head, not outliers.
            if !agrees {
                self.rejected.clear();
            }
            self.rejected.push(*pose);
            if self.rejected.len() as u32 >= self.config.restart_after_rejections.max(1) {
                self.start(time_s, pose);
                return Applied::Restarted { distance2 };
            }
            if gated {
                self.state = Some(state);
                return Applied::Gated { distance2 };
            }
        }
        self.rejected.clear();
        let p = state.covariance;
        let ph: SMatrix<f64, 12, 6> = p.fixed_view::<12, 6>(0, 0).into_owned();
        let gain = ph * s_inv;
        let delta = gain * innovation;
        state.rotation = Rotation3::from_scaled_axis(Vector3::new(delta[0], delta[1], delta[2]))
            * state.rotation;
        state.translation += Vector3::new(delta[3], delta[4], delta[5]);
        state.angular_velocity += Vector3::new(delta[6], delta[7], delta[8]);
        state.linear_velocity += Vector3::new(delta[9], delta[10], delta[11]);
        state.rotation.renormalize();
        // P ← (I − K H) P, symmetrised against rounding.
        let mut kh = Mat12::zeros();
        kh.fixed_view_mut::<12, 6>(0, 0).copy_from(&gain);
        let updated = (Mat12::identity() - kh) * p;
        state.covariance = 0.5 * (updated + updated.transpose());
        state.updated_s = time_s;
        self.state = Some(state);
        Applied::Updated { distance2 }
    }

    /// The tracked pose at `time_s` (later than the last measurement:
    /// extrapolated on the capped velocity, unless the track has coasted for
    /// longer than `max_coast_s`). `None` before the first measurement.
    pub fn pose_at(&self, time_s: f64) -> Option<Pose> {
        let mut state = self.state.clone()?;
        state.propagate_to(time_s, &self.config);
        Some(Pose::new(state.rotation, state.translation))
    }

    /// The tracked angular and linear speed (deg/s, mm/s), as capped for extrapolation.
    pub fn speeds(&self) -> Option<(f64, f64)> {
        let s = self.state.as_ref()?;
        let (w, v) = s.capped_velocities(&self.config);
        Some((w.norm().to_degrees(), v.norm()))
    }

    fn start(&mut self, time_s: f64, pose: &Pose) {
        let c = &self.config;
        let mut p = Mat12::zeros();
        let var = [
            c.measurement_rotation_deg.to_radians().powi(2),
            c.measurement_translation_mm.powi(2),
            // The head may already be moving: a loose prior on the velocity.
            (c.max_angular_speed_deg_s.to_radians() / 3.0).powi(2),
            (c.max_linear_speed_mm_s / 3.0).powi(2),
        ];
        for (block, v) in var.iter().enumerate() {
            for i in 0..3 {
                p[(block * 3 + i, block * 3 + i)] = *v;
            }
        }
        self.rejected.clear();
        self.state = Some(State {
            time_s,
            updated_s: time_s,
            rotation: pose.rotation,
            translation: pose.translation,
            angular_velocity: Vector3::zeros(),
            linear_velocity: Vector3::zeros(),
            covariance: p,
        });
    }
}

impl State {
    fn capped_velocities(&self, c: &TrackingConfig) -> (Vector3<f64>, Vector3<f64>) {
        let cap = |v: Vector3<f64>, max: f64| {
            let n = v.norm();
            if n > max { v * (max / n) } else { v }
        };
        (
            cap(
                self.angular_velocity,
                c.max_angular_speed_deg_s.to_radians(),
            ),
            cap(self.linear_velocity, c.max_linear_speed_mm_s),
        )
    }

    /// Moves the state forward to `time_s` (never backward: a late or
    /// re-sent navigator is measured at the state's own time).
    fn propagate_to(&mut self, time_s: f64, c: &TrackingConfig) {
        let dt = time_s - self.time_s;
        if !(dt.is_finite() && dt > 0.0) {
            return;
        }
        // Only the part of the interval within `max_coast_s` of the last
        // applied measurement moves the pose on the velocity.
        let moving = (self.updated_s + c.max_coast_s - self.time_s).clamp(0.0, dt);
        let (w, v) = self.capped_velocities(c);
        self.rotation = Rotation3::from_scaled_axis(w * moving) * self.rotation;
        self.rotation.renormalize();
        self.translation += v * moving;
        let mut f = Mat12::identity();
        for i in 0..6 {
            f[(i, i + 6)] = dt;
        }
        let mut q = Mat12::zeros();
        // (deg/s)²/s → (rad/s)²/s.
        let qr = c.process_rotation * 1f64.to_radians().powi(2);
        for (offset, density) in [(0, qr), (3, c.process_translation)] {
            for i in 0..3 {
                let (a, b) = (offset + i, offset + i + 6);
                q[(a, a)] = density * dt.powi(3) / 3.0;
                q[(a, b)] = density * dt.powi(2) / 2.0;
                q[(b, a)] = density * dt.powi(2) / 2.0;
                q[(b, b)] = density * dt;
            }
        }
        self.covariance = f * self.covariance * f.transpose() + q;
        self.time_s = time_s;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose_at_angle(deg: f64, x_mm: f64) -> Pose {
        Pose::new(
            Rotation3::from_axis_angle(&Vector3::z_axis(), deg.to_radians())
                * Rotation3::from_euler_angles(0.3, -0.2, 0.5),
            Vector3::new(x_mm, 10.0, -5.0),
        )
    }

    fn angle_deg(a: &Pose, b: &Pose) -> f64 {
        rotation_error(&a.rotation, &b.rotation).to_degrees()
    }

    #[test]
    fn a_steady_head_stays_where_it_is() {
        let mut t = Tracker::new(TrackingConfig::default());
        assert!(t.pose_at(0.0).is_none());
        let p = pose_at_angle(20.0, 3.0);
        assert_eq!(t.measure(0.0, &p, 1.0), Applied::Started);
        for k in 1..10 {
            assert!(matches!(
                t.measure(k as f64 * 2.0, &p, 1.0),
                Applied::Updated { .. }
            ));
        }
        let at = t.pose_at(20.0).expect("tracked");
        assert!(angle_deg(&at, &p) < 1e-4, "{}", angle_deg(&at, &p));
        assert!((at.translation - p.translation).norm() < 1e-6);
    }

    #[test]
    fn a_steady_rotation_is_predicted_across_the_slice_delay() {
        // 2°/s about z and 0.5 mm/s along x, a navigator every 2 s.
        let mut t = Tracker::new(TrackingConfig::default());
        for k in 0..15 {
            let time = k as f64 * 2.0;
            t.measure(time, &pose_at_angle(2.0 * time, 0.5 * time), 1.0);
        }
        let (w, v) = t.speeds().expect("tracked");
        assert!((w - 2.0).abs() < 0.2, "angular speed {w}");
        assert!((v - 0.5).abs() < 0.1, "linear speed {v}");
        // One second after the last navigator (28 s): the head is at 58°.
        let predicted = t.pose_at(29.0).expect("tracked");
        let truth = pose_at_angle(58.0, 14.5);
        assert!(
            angle_deg(&predicted, &truth) < 0.5,
            "{}",
            angle_deg(&predicted, &truth)
        );
        assert!((predicted.translation - truth.translation).norm() < 0.3);
        // Not predicting (the pose at the navigator) lags by the delay's motion.
        let now = t.pose_at(28.0).expect("tracked");
        assert!((angle_deg(&now, &truth) - 2.0).abs() < 0.5);
    }

    #[test]
    fn one_flip_is_gated_and_leaves_the_track_alone() {
        let mut t = Tracker::new(TrackingConfig::default());
        let p = pose_at_angle(10.0, 0.0);
        for k in 0..5 {
            t.measure(k as f64 * 2.0, &p, 1.0);
        }
        let flipped = Pose::new(
            p.rotation * Rotation3::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI),
            p.translation,
        );
        assert!(matches!(
            t.measure(10.0, &flipped, 1.0),
            Applied::Gated { .. }
        ));
        assert!(angle_deg(&t.pose_at(12.0).expect("tracked"), &p) < 0.1);
        assert!(matches!(t.measure(12.0, &p, 1.0), Applied::Updated { .. }));
    }

    #[test]
    fn a_real_move_restarts_the_track_after_it_is_seen_twice() {
        // A calm head: the gate holds back a 90° move.
        let calm = TrackingConfig {
            process_rotation: 1.0,
            ..TrackingConfig::default()
        };
        let mut t = Tracker::new(calm.clone());
        let p = pose_at_angle(10.0, 0.0);
        for k in 0..5 {
            t.measure(k as f64 * 2.0, &p, 1.0);
        }
        let moved = pose_at_angle(100.0, 0.0);
        assert!(matches!(
            t.measure(10.0, &moved, 1.0),
            Applied::Gated { .. }
        ));
        assert!(matches!(
            t.measure(12.0, &moved, 1.0),
            Applied::Restarted { .. }
        ));
        assert!(angle_deg(&t.pose_at(12.0).expect("tracked"), &moved) < 1e-6);
        // Two gated estimates that disagree with each other restart nothing.
        let mut u = Tracker::new(calm);
        for k in 0..5 {
            u.measure(k as f64 * 2.0, &p, 1.0);
        }
        assert!(matches!(
            u.measure(10.0, &moved, 1.0),
            Applied::Gated { .. }
        ));
        assert!(matches!(
            u.measure(12.0, &pose_at_angle(-80.0, 0.0), 1.0),
            Applied::Gated { .. }
        ));
    }

    #[test]
    fn an_unconfident_estimate_moves_the_track_less() {
        let run = |scale: f64| {
            let mut t = Tracker::new(TrackingConfig::default());
            let p = pose_at_angle(0.0, 0.0);
            for k in 0..5 {
                t.measure(k as f64 * 2.0, &p, 1.0);
            }
            t.measure(10.0, &pose_at_angle(8.0, 0.0), scale);
            angle_deg(&t.pose_at(10.0).expect("tracked"), &p)
        };
        let (sure, unsure) = (run(1.0), run(4.0));
        assert!(sure > 1.0 && unsure < 0.5 * sure, "{sure} {unsure}");
    }

    #[test]
    fn coasting_stops_extrapolating_and_speeds_are_capped() {
        let config = TrackingConfig {
            max_coast_s: 3.0,
            ..TrackingConfig::default()
        };
        let mut t = Tracker::new(config);
        for k in 0..10 {
            let time = k as f64;
            t.measure(time, &pose_at_angle(3.0 * time, 0.0), 1.0);
        }
        // 3 s of coasting at ~3°/s, then frozen.
        let a = t.pose_at(12.0).expect("tracked");
        let b = t.pose_at(100.0).expect("tracked");
        assert!(angle_deg(&a, &b) < 1e-4, "{}", angle_deg(&a, &b));
        assert!((angle_deg(&a, &pose_at_angle(27.0, 0.0)) - 9.0).abs() < 1.0);
        // A wild track never extrapolates beyond the caps.
        let mut w = Tracker::new(TrackingConfig::default());
        w.measure(0.0, &pose_at_angle(0.0, 0.0), 1.0);
        w.measure(0.1, &pose_at_angle(5.0, 0.0), 1.0);
        let (speed, _) = w.speeds().expect("tracked");
        assert!(speed <= 30.0 + 1e-9, "{speed}");
    }

    #[test]
    fn time_never_runs_backwards_and_bad_settings_are_named() {
        let mut t = Tracker::new(TrackingConfig::default());
        let p = pose_at_angle(0.0, 0.0);
        t.measure(10.0, &p, 1.0);
        // An older navigator arriving late is measured at the track's time.
        assert!(matches!(
            t.measure(5.0, &p, f64::NAN),
            Applied::Updated { .. }
        ));
        assert!(TrackingConfig::default().problems().is_empty());
        let bad = TrackingConfig {
            gate_chi2: 0.0,
            slice_delay_s: -1.0,
            ..TrackingConfig::default()
        };
        let why = bad.problems();
        assert_eq!(why.len(), 2, "{why:?}");
        assert!(why[0].contains("gate_chi2") && why[1].contains("slice_delay_s"));
    }
}
