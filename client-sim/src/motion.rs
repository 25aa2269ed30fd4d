//! A stochastic model of fetal head motion, sampled once per TR.
//!
//! Three regimes, as seen in fetal MRI time series:
//! - **quiet**: the head is nearly still (sub-degree jitter);
//! - **drift**: slow, steady rotation about a random axis and a slow
//!   translation, for a few TRs;
//! - **sudden**: a jump of tens of degrees with some translation between two
//!   consecutive TRs (a fetal kick or turn).
//!
//! Quiet and drift alternate with geometric durations; a sudden jump can
//! interrupt either with a fixed probability per TR. Translation is pulled
//! back towards the start (the head stays in the uterus) and is bounded.
//! Rotations compose about the head origin: R_{k+1} = ΔR R_k, with ΔR's axis
//! in world coordinates.

use std::path::Path;

use e3pose_core::Pose;
use nalgebra::{Quaternion, Rotation3, Unit, UnitQuaternion, Vector3};

use crate::SimError;
use crate::rng::{SimRng, normal, rng_from_seed, uniform, unit_vector};

/// Regime of the head during one TR.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum MotionState {
    Quiet,
    Drift,
    Sudden,
}

impl MotionState {
    pub fn name(self) -> &'static str {
        match self {
            MotionState::Quiet => "quiet",
            MotionState::Drift => "drift",
            MotionState::Sudden => "sudden",
        }
    }
}

impl std::str::FromStr for MotionState {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim() {
            "quiet" => Ok(MotionState::Quiet),
            "drift" => Ok(MotionState::Drift),
            "sudden" => Ok(MotionState::Sudden),
            other => Err(format!("unknown motion state {other:?}")),
        }
    }
}

/// Parameters of the motion model. Angles in degrees, lengths in mm, per TR.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionModel {
    pub tr_s: f64,
    /// Standard deviation of the per-TR rotation jitter in every regime.
    pub jitter_deg: f64,
    /// Standard deviation of the per-TR translation jitter (per axis).
    pub jitter_mm: f64,
    /// Mean length of a quiet period (TRs).
    pub mean_quiet_trs: f64,
    /// Mean length of a drift period (TRs).
    pub mean_drift_trs: f64,
    /// Drift angular speed range (°/TR).
    pub drift_deg: (f64, f64),
    /// Drift translation speed range (mm/TR).
    pub drift_mm: (f64, f64),
    /// Probability per TR of a sudden jump.
    pub sudden_probability: f64,
    /// Sudden rotation range (°).
    pub sudden_deg: (f64, f64),
    /// Sudden translation range (mm).
    pub sudden_mm: (f64, f64),
    /// Fraction of the offset from the start removed each TR (0..1).
    pub restoring: f64,
    /// Largest distance of the head from its start position (mm).
    pub max_offset_mm: f64,
}

impl Default for MotionModel {
    /// Moderate motion: mostly quiet, a drift every ~20 TRs, a sudden jump
    /// about every 40 TRs (2 minutes at TR = 3 s).
    fn default() -> Self {
        Self {
            tr_s: 3.0,
            jitter_deg: 0.3,
            jitter_mm: 0.2,
            mean_quiet_trs: 15.0,
            mean_drift_trs: 6.0,
            drift_deg: (0.5, 3.0),
            drift_mm: (0.2, 1.0),
            sudden_probability: 0.025,
            sudden_deg: (15.0, 60.0),
            sudden_mm: (2.0, 12.0),
            restoring: 0.03,
            max_offset_mm: 25.0,
        }
    }
}

impl MotionModel {
    /// A sedated-like fetus: jitter only.
    pub fn still() -> Self {
        Self {
            sudden_probability: 0.0,
            mean_drift_trs: 1.0,
            mean_quiet_trs: 1e9,
            ..Self::default()
        }
    }

    /// An active fetus: frequent drifts and jumps.
    pub fn active() -> Self {
        Self {
            mean_quiet_trs: 6.0,
            mean_drift_trs: 6.0,
            sudden_probability: 0.08,
            drift_deg: (1.0, 5.0),
            ..Self::default()
        }
    }

    pub fn validate(&self) -> Result<(), SimError> {
        use crate::check_range as r;
        r("TR (s)", self.tr_s, 1e-3, 1e3)?;
        r("jitter (deg)", self.jitter_deg, 0.0, 45.0)?;
        r("jitter (mm)", self.jitter_mm, 0.0, 50.0)?;
        r("mean quiet TRs", self.mean_quiet_trs, 1.0, 1e12)?;
        r("mean drift TRs", self.mean_drift_trs, 1.0, 1e12)?;
        r("sudden probability", self.sudden_probability, 0.0, 1.0)?;
        r("restoring", self.restoring, 0.0, 1.0)?;
        r("max offset (mm)", self.max_offset_mm, 0.0, 1e4)?;
        for (name, (lo, hi), max) in [
            ("drift speed (deg/TR)", self.drift_deg, 180.0),
            ("drift speed (mm/TR)", self.drift_mm, 100.0),
            ("sudden rotation (deg)", self.sudden_deg, 180.0),
            ("sudden translation (mm)", self.sudden_mm, 200.0),
        ] {
            r(name, lo, 0.0, max)?;
            r(name, hi, lo, max)?;
        }
        Ok(())
    }

    /// `n` poses, one per TR, starting at `start` (the first sample is `start`).
    pub fn simulate(&self, start: &Pose, n: usize, seed: u64) -> Result<Trajectory, SimError> {
        self.validate()?;
        let mut rng = rng_from_seed(seed);
        let mut samples = Vec::with_capacity(n);
        let mut pose = *start;
        let mut state = MotionState::Quiet;
        let mut drift = Drift::new(self, &mut rng);
        for k in 0..n {
            if k > 0 {
                let sudden = uniform(&mut rng, 0.0, 1.0) < self.sudden_probability;
                let (rot, step) = if sudden {
                    state = MotionState::Sudden;
                    let angle =
                        uniform(&mut rng, self.sudden_deg.0, self.sudden_deg.1).to_radians();
                    let r = crate::rng::random_axis_rotation(&mut rng, angle);
                    let t = unit_vector(&mut rng)
                        * uniform(&mut rng, self.sudden_mm.0, self.sudden_mm.1);
                    (r, t)
                } else {
                    // leave the current regime with probability 1/mean length
                    let leave = |m: f64, rng: &mut SimRng| uniform(rng, 0.0, 1.0) < 1.0 / m;
                    state = match state {
                        MotionState::Quiet if leave(self.mean_quiet_trs, &mut rng) => {
                            drift = Drift::new(self, &mut rng);
                            MotionState::Drift
                        }
                        MotionState::Drift if leave(self.mean_drift_trs, &mut rng) => {
                            MotionState::Quiet
                        }
                        MotionState::Sudden => MotionState::Quiet,
                        s => s,
                    };
                    match state {
                        MotionState::Drift => (Rotation3::new(drift.omega), drift.velocity),
                        _ => (Rotation3::identity(), Vector3::zeros()),
                    }
                };
                let jitter = Rotation3::new(
                    Vector3::new(normal(&mut rng), normal(&mut rng), normal(&mut rng))
                        * self.jitter_deg.to_radians(),
                );
                let jt = Vector3::new(normal(&mut rng), normal(&mut rng), normal(&mut rng))
                    * self.jitter_mm;
                let mut t = pose.translation + step + jt;
                t -= (t - start.translation) * self.restoring;
                let off = t - start.translation;
                if off.norm() > self.max_offset_mm {
                    t = start.translation + off * (self.max_offset_mm / off.norm());
                }
                pose = Pose::new(jitter * rot * pose.rotation, t);
            }
            samples.push(TrajectorySample {
                time_s: k as f64 * self.tr_s,
                state,
                pose,
            });
        }
        Ok(Trajectory { samples })
    }
}

struct Drift {
    omega: Vector3<f64>,
    velocity: Vector3<f64>,
}

impl Drift {
    fn new(m: &MotionModel, rng: &mut SimRng) -> Drift {
        let speed = uniform(rng, m.drift_deg.0, m.drift_deg.1).to_radians();
        let v = uniform(rng, m.drift_mm.0, m.drift_mm.1);
        Drift {
            omega: unit_vector(rng) * speed,
            velocity: unit_vector(rng) * v,
        }
    }
}

/// One TR of a trajectory.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrajectorySample {
    pub time_s: f64,
    pub state: MotionState,
    /// Head pose (head frame → world LPS).
    pub pose: Pose,
}

/// A head trajectory, one pose per TR.
///
/// CSV format (header required, `#` comment lines allowed):
/// `index,time_s,state,t_x,t_y,t_z,q_w,q_x,q_y,q_z` — translation = head
/// origin in world LPS mm, (q_w, q_x, q_y, q_z) = unit quaternion of the head
/// rotation R (head → world), state one of quiet/drift/sudden.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Trajectory {
    pub samples: Vec<TrajectorySample>,
}

pub const TRAJECTORY_HEADER: &str = "index,time_s,state,t_x,t_y,t_z,q_w,q_x,q_y,q_z";

impl Trajectory {
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    pub fn poses(&self) -> impl Iterator<Item = &Pose> {
        self.samples.iter().map(|s| &s.pose)
    }

    /// The pose at time `t_s` between samples: rotation by slerp, translation
    /// linearly (the model says nothing finer than a TR). Before the first
    /// sample or after the last, the end pose holds. `None` when empty.
    pub fn pose_at(&self, t_s: f64) -> Option<Pose> {
        let first = self.samples.first()?;
        let after = self.samples.partition_point(|s| s.time_s <= t_s);
        if after == 0 || !t_s.is_finite() {
            return Some(first.pose);
        }
        let a = &self.samples[after - 1];
        let Some(b) = self.samples.get(after) else {
            return Some(a.pose);
        };
        let span = b.time_s - a.time_s;
        let w = if span > 0.0 {
            ((t_s - a.time_s) / span).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let qa = UnitQuaternion::from_rotation_matrix(&a.pose.rotation);
        let qb = UnitQuaternion::from_rotation_matrix(&b.pose.rotation);
        // Slerp is undefined for antipodal pairs; fall back to the earlier pose.
        let q = qa.try_slerp(&qb, w, 1e-9).unwrap_or(qa);
        Some(Pose::new(
            q.to_rotation_matrix(),
            a.pose.translation * (1.0 - w) + b.pose.translation * w,
        ))
    }

    /// Rotation (degrees) between consecutive TRs.
    pub fn step_angles_deg(&self) -> Vec<f64> {
        self.samples
            .windows(2)
            .map(|w| {
                e3pose_core::metrics::rotation_error(&w[0].pose.rotation, &w[1].pose.rotation)
                    .to_degrees()
            })
            .collect()
    }

    pub fn to_csv(&self) -> String {
        let mut s = String::from(TRAJECTORY_HEADER);
        s.push('\n');
        for (k, x) in self.samples.iter().enumerate() {
            let q = UnitQuaternion::from_rotation_matrix(&x.pose.rotation);
            let t = &x.pose.translation;
            s.push_str(&format!(
                "{k},{:.6},{},{:.9},{:.9},{:.9},{:.12},{:.12},{:.12},{:.12}\n",
                x.time_s,
                x.state.name(),
                t.x,
                t.y,
                t.z,
                q.w,
                q.i,
                q.j,
                q.k
            ));
        }
        s
    }

    pub fn write_csv(&self, path: &Path) -> Result<(), SimError> {
        std::fs::write(path, self.to_csv()).map_err(|e| SimError::io(path, e))
    }

    pub fn read_csv(path: &Path) -> Result<Trajectory, SimError> {
        let text = std::fs::read_to_string(path).map_err(|e| SimError::io(path, e))?;
        Self::from_csv(&text, &path.display().to_string())
    }

    /// Parses the CSV format above; `origin` names the source in errors.
    pub fn from_csv(text: &str, origin: &str) -> Result<Trajectory, SimError> {
        let err = |line: usize, reason: String| SimError::Csv {
            path: origin.to_string(),
            line,
            reason,
        };
        let mut lines = text
            .lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty() && !l.trim_start().starts_with('#'));
        let (hl, header) = lines.next().ok_or_else(|| err(1, "empty file".into()))?;
        let cols: Vec<&str> = header.split(',').map(str::trim).collect();
        let expected: Vec<&str> = TRAJECTORY_HEADER.split(',').collect();
        if cols != expected {
            return Err(err(hl + 1, format!("header must be {TRAJECTORY_HEADER:?}")));
        }
        let mut samples = Vec::new();
        for (n, line) in lines {
            let f: Vec<&str> = line.split(',').map(str::trim).collect();
            if f.len() != expected.len() {
                return Err(err(
                    n + 1,
                    format!("{} fields, expected {}", f.len(), expected.len()),
                ));
            }
            let num = |i: usize| -> Result<f64, SimError> {
                let v: f64 = f[i].parse().map_err(|_| {
                    err(
                        n + 1,
                        format!("{}: {:?} is not a number", expected[i], f[i]),
                    )
                })?;
                if v.is_finite() {
                    Ok(v)
                } else {
                    Err(err(n + 1, format!("{} is not finite", expected[i])))
                }
            };
            let state: MotionState = f[2].parse().map_err(|e| err(n + 1, e))?;
            let q = Quaternion::new(num(6)?, num(7)?, num(8)?, num(9)?);
            let norm = q.norm();
            if (norm - 1.0).abs() > 1e-3 {
                return Err(err(n + 1, format!("quaternion norm {norm} is not 1")));
            }
            let rotation = UnitQuaternion::from_quaternion(q).to_rotation_matrix();
            let translation = Vector3::new(num(3)?, num(4)?, num(5)?);
            samples.push(TrajectorySample {
                time_s: num(1)?,
                state,
                pose: Pose::new(rotation, translation),
            });
        }
        Ok(Trajectory { samples })
    }
}

/// A rotation by `deg` degrees about `axis` (helper for callers and tests).
pub fn rotation_deg(axis: Vector3<f64>, deg: f64) -> Rotation3<f64> {
    Rotation3::from_axis_angle(&Unit::new_normalize(axis), deg.to_radians())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pose_at_interpolates_between_trs() {
        let start = Pose::new(Rotation3::identity(), Vector3::new(0.0, 0.0, 0.0));
        let end = Pose::new(
            rotation_deg(Vector3::z(), 40.0),
            Vector3::new(10.0, 0.0, -4.0),
        );
        let t = Trajectory {
            samples: [(0.0, start), (3.0, end)]
                .into_iter()
                .map(|(time_s, pose)| TrajectorySample {
                    time_s,
                    state: MotionState::Drift,
                    pose,
                })
                .collect(),
        };
        let mid = t.pose_at(0.75).expect("pose");
        let angle = e3pose_core::metrics::rotation_error(&mid.rotation, &start.rotation);
        assert!((angle.to_degrees() - 10.0).abs() < 1e-9);
        assert!((mid.translation - Vector3::new(2.5, 0.0, -1.0)).norm() < 1e-12);
        assert_eq!(t.pose_at(-1.0), Some(start));
        assert_eq!(t.pose_at(3.0), Some(end));
        assert_eq!(t.pose_at(99.0), Some(end));
        assert_eq!(Trajectory::default().pose_at(0.0), None);
    }

    #[test]
    fn regimes_have_the_expected_step_sizes() {
        let start = Pose::new(
            rotation_deg(Vector3::new(1.0, 2.0, 3.0), 40.0),
            Vector3::new(10.0, -20.0, 5.0),
        );
        let t = MotionModel::default()
            .simulate(&start, 2000, 5)
            .expect("valid model");
        assert_eq!(t.len(), 2000);
        assert_eq!(t.samples[0].pose, start);
        let steps = t.step_angles_deg();
        let mut counts = [0usize; 3];
        for (k, a) in steps.iter().enumerate() {
            match t.samples[k + 1].state {
                MotionState::Sudden => {
                    counts[2] += 1;
                    assert!(*a > 12.0 && *a < 64.0, "sudden step {a}");
                }
                MotionState::Quiet => {
                    counts[0] += 1;
                    assert!(*a < 2.5, "quiet step {a}");
                }
                MotionState::Drift => {
                    counts[1] += 1;
                    assert!(*a < 5.0, "drift step {a}");
                }
            }
        }
        // all three regimes occur, quiet dominates
        assert!(
            counts[2] >= 20 && counts[1] >= 200 && counts[0] > counts[1],
            "{counts:?}"
        );
        for s in &t.samples {
            assert!((s.pose.translation - start.translation).norm() <= 25.0 + 1e-9);
        }
        // reproducible from the seed
        assert_eq!(
            t,
            MotionModel::default()
                .simulate(&start, 2000, 5)
                .expect("valid")
        );
        assert_ne!(
            t,
            MotionModel::default()
                .simulate(&start, 2000, 6)
                .expect("valid")
        );
    }

    #[test]
    fn csv_round_trip_and_errors() {
        let t = MotionModel::active()
            .simulate(&Pose::identity(), 50, 1)
            .expect("valid");
        let back = Trajectory::from_csv(&t.to_csv(), "mem").expect("parses");
        assert_eq!(back.len(), 50);
        for (a, b) in t.samples.iter().zip(&back.samples) {
            assert_eq!(a.state, b.state);
            assert!((a.pose.translation - b.pose.translation).norm() < 1e-6);
            assert!((a.pose.rotation.matrix() - b.pose.rotation.matrix()).norm() < 1e-9);
        }
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("traj.csv");
        t.write_csv(&path).expect("writes");
        assert_eq!(Trajectory::read_csv(&path).expect("reads").len(), 50);

        let bad_header = "index,time\n0,0\n";
        assert!(matches!(
            Trajectory::from_csv(bad_header, "x"),
            Err(SimError::Csv { line: 1, .. })
        ));
        let bad_q = format!("{TRAJECTORY_HEADER}\n0,0,quiet,0,0,0,2,0,0,0\n");
        assert!(matches!(
            Trajectory::from_csv(&bad_q, "x"),
            Err(SimError::Csv { line: 2, .. })
        ));
        let bad_state = format!("# comment\n{TRAJECTORY_HEADER}\n0,0,asleep,0,0,0,1,0,0,0\n");
        assert!(matches!(
            Trajectory::from_csv(&bad_state, "x"),
            Err(SimError::Csv { line: 3, .. })
        ));
        let nan = format!("{TRAJECTORY_HEADER}\n0,0,quiet,NaN,0,0,1,0,0,0\n");
        assert!(Trajectory::from_csv(&nan, "x").is_err());
        assert!(
            MotionModel {
                sudden_deg: (30.0, 10.0),
                ..MotionModel::default()
            }
            .validate()
            .is_err()
        );
    }
}
