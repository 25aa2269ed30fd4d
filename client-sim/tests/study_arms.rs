//! The study's arms and injected flips end to end over a stand-in server that
//! knows the true head pose and reads a navigator's affine as it is sent: a
//! half-turned navigator gets the true pose turned half a turn about the FOV
//! axis, as a pose estimator reading the turned affine would report it.

mod support;

use std::sync::{Arc, Mutex};

use e3pose_client_sim::link::{Closed, LinkError, PoseLink};
use e3pose_client_sim::scan::scene;
use e3pose_client_sim::study::{Arm, StudyConfig, markdown, report_from_stacks, run_slice_study};
use e3pose_core::Pose;
use e3pose_core::geometry::{StackPlan, prescribe};
use e3pose_proto::convert::{plane_to_wire, vec3};
use e3pose_proto::v1;
use nalgebra::{Matrix4, Point3, Rotation3, Translation3, Vector3};
use support::Oracle;

/// What every session of the stand-in saw: its tracking option and the
/// indices of the navigators that arrived half-turned.
#[derive(Debug, Default, Clone)]
struct Seen {
    sessions: Vec<(Option<i32>, Vec<u32>)>,
}

struct TurnReadingOracle {
    oracle: Oracle,
    seen: Arc<Mutex<Seen>>,
}

impl PoseLink for TurnReadingOracle {
    async fn open(
        &mut self,
        request: v1::StartSessionRequest,
    ) -> Result<v1::StartSessionResponse, LinkError> {
        let tracking = request.options.as_ref().and_then(|o| o.tracking);
        self.seen
            .lock()
            .expect("lock")
            .sessions
            .push((tracking, Vec::new()));
        self.oracle.open(request).await
    }

    async fn exchange(&mut self, nav: v1::Navigator) -> Result<v1::Prescription, LinkError> {
        let affine = Matrix4::from_row_slice(&nav.affine);
        // The simulator's navigators have LPS axes: a reversed first axis is
        // the half turn about the third.
        let turned = affine[(0, 0)] < 0.0;
        if turned {
            let mut seen = self.seen.lock().expect("lock");
            let last = seen.sessions.len() - 1;
            seen.sessions[last].1.push(nav.index);
        }
        let index = nav.index;
        let time = nav.acquisition_time_s;
        let dims: Vec<f64> = nav.dims.iter().map(|&d| (d as f64 - 1.0) / 2.0).collect();
        let mut reply = self.oracle.exchange(nav).await?;
        if turned && index > 0 {
            // The pose as read through the turned affine: the world turned
            // half a turn about the FOV axis through the FOV centre.
            let c = affine.transform_point(&Point3::new(dims[0], dims[1], dims[2]));
            let turn = Translation3::from(c.coords).to_homogeneous()
                * Rotation3::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI)
                    .to_homogeneous()
                * Translation3::from(-c.coords).to_homogeneous();
            let truth: Pose = self.oracle.trajectory.pose_at(time).expect("trajectory");
            let m = turn * truth.to_matrix();
            let r = Rotation3::from_matrix_unchecked(m.fixed_view::<3, 3>(0, 0).into_owned());
            let pose = Pose::new(r, m.fixed_view::<3, 1>(0, 3).into_owned());
            let plane = prescribe(&pose, &self.oracle.plan.slices[index as usize]);
            let rm = pose.rotation.matrix();
            reply.pose = Some(v1::Pose {
                rotation: (0..3)
                    .flat_map(|i| (0..3).map(move |j| rm[(i, j)]))
                    .collect(),
                translation: Some(vec3(&pose.translation)),
            });
            reply.next_plane = Some(plane_to_wire(&plane));
        }
        Ok(reply)
    }

    fn take_stray(&mut self) -> Vec<v1::Prescription> {
        self.oracle.take_stray()
    }

    async fn close(&mut self) -> Result<Closed, LinkError> {
        self.oracle.close().await
    }
}

fn config(inject_flips: f64) -> StudyConfig {
    StudyConfig {
        stacks: 3,
        min_slices: 6,
        max_slices: 6,
        motion: e3pose_client_sim::MotionModel::active(),
        arms: vec![Arm::Raw, Arm::Tracked, Arm::Predicted],
        inject_flips,
        ..Default::default()
    }
}

async fn run(config: &StudyConfig) -> (e3pose_client_sim::study::StudyReport, Seen) {
    let seen = Arc::new(Mutex::new(Seen::default()));
    let connect = |n: usize| {
        let config = config.clone();
        let seen = seen.clone();
        async move {
            let (scan, _) = config.stack(n).expect("stack");
            let (_, trajectory) = scene(&scan).expect("scene");
            let plan = StackPlan::parallel(
                scan.orientation,
                scan.slices,
                scan.thickness_mm,
                scan.spacing_mm,
            )
            .expect("plan");
            Ok::<_, LinkError>(TurnReadingOracle {
                oracle: Oracle {
                    trajectory,
                    plan,
                    fov_centres: Vec::new(),
                },
                seen,
            })
        }
    };
    let report = run_slice_study(connect, config, |_| {})
        .await
        .expect("study");
    let seen = seen.lock().expect("lock").clone();
    (report, seen)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_arm_runs_every_stack_with_its_tracking_option_and_the_same_flips() {
    let config = config(0.3);
    let (report, seen) = run(&config).await;
    // One session per stack and arm, in that order, each with its option.
    assert_eq!(seen.sessions.len(), 3 * 3);
    let options: Vec<Option<i32>> = seen.sessions.iter().map(|s| s.0).collect();
    let one = [
        Some(v1::Tracking::Raw as i32),
        Some(v1::Tracking::Tracked as i32),
        Some(v1::Tracking::Predicted as i32),
    ];
    assert_eq!(options, [one, one, one].concat());
    let mut flipped = 0;
    for (n, stack) in report.stacks.iter().enumerate() {
        assert_eq!(stack.index, n);
        assert_eq!(
            stack
                .arms
                .iter()
                .map(|a| a.arm.as_str())
                .collect::<Vec<_>>(),
            ["raw", "tracked", "tracked + predicted"]
        );
        // The recorded flips are what the server received, in every arm.
        for a in 0..3 {
            assert_eq!(
                seen.sessions[3 * n + a].1,
                stack.injected_flips,
                "stack {n}"
            );
        }
        // And what the deterministic draw says.
        let inj = config.injection_of(n);
        let expect: Vec<u32> = (0..stack.slices as u32).filter(|&k| inj.flips(k)).collect();
        assert_eq!(stack.injected_flips, expect);
        flipped += stack.injected_flips.len();
        for arm in &stack.arms {
            assert_eq!(
                arm.flipped_slices
                    .iter()
                    .map(|f| f.index)
                    .collect::<Vec<_>>(),
                stack.injected_flips
            );
            // A flipped navigator's slice is scored as acquired: the
            // stand-in follows the half-turned head, so the slice is ~180° off.
            for f in arm.flipped_slices.iter().filter(|f| f.index > 0) {
                let o = f.obliqueness_deg.expect("scored");
                assert!(o > 150.0, "stack {n} slice {}: {o}", f.index);
                assert_eq!(arm.slice_obliqueness_deg[f.index as usize], Some(o));
            }
            assert_eq!(arm.slice_statuses.len(), stack.slices);
        }
        // The stand-in ignores the tracking option: the arms agree exactly.
        assert_eq!(stack.arms[0].e3pose, stack.arms[1].e3pose);
        assert_eq!(stack.arms[0].e3pose, stack.arms[2].e3pose);
        // The single-arm fields are the first arm's.
        assert_eq!(stack.e3pose, stack.arms[0].e3pose);
    }
    assert!(flipped > 0, "p = 0.3 over 18 navigators flipped none");
    // Per metric: three arms against blind, two against raw.
    assert_eq!(report.arm_comparisons.len(), 4 * 5);
    for c in report.arm_comparisons.iter().filter(|c| c.b == "raw") {
        assert_eq!(c.mean_difference, Some(0.0), "{}", c.metric);
        assert_eq!(c.wilcoxon.expect("test").p_value, 1.0);
    }
    // The stacks read back (as from stacks.partial.jsonl) give the same tables.
    let lines: Vec<String> = report
        .stacks
        .iter()
        .map(|s| serde_json::to_string(s).expect("json"))
        .collect();
    let back: Vec<e3pose_client_sim::study::StackResult> = lines
        .iter()
        .map(|l| serde_json::from_str(l).expect("parse"))
        .collect();
    let again = report_from_stacks(&config, back).expect("report");
    // (Floats may lose their last bit through JSON: compare what is reported.)
    assert_eq!(again.arm_comparisons.len(), report.arm_comparisons.len());
    for (x, y) in again.arm_comparisons.iter().zip(&report.arm_comparisons) {
        assert_eq!((x.metric, x.a, x.b, x.n), (y.metric, y.a, y.b, y.n));
    }
    assert_eq!(markdown(&again), markdown(&report));
    let md = markdown(&report);
    assert!(md.contains("## Arms"), "{md}");
    assert!(md.contains("| obliqueness (deg) | tracked | raw |"), "{md}");
    assert!(md.contains("Injected flips: probability 0.3"), "{md}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_same_seed_flips_the_same_navigators_and_no_injection_flips_none() {
    let (a, _) = run(&config(0.3)).await;
    let (b, _) = run(&config(0.3)).await;
    for (x, y) in a.stacks.iter().zip(&b.stacks) {
        assert_eq!(x.injected_flips, y.injected_flips);
        assert_eq!(x.arms[0].e3pose, y.arms[0].e3pose);
    }
    let (none, seen) = run(&config(0.0)).await;
    assert!(seen.sessions.iter().all(|s| s.1.is_empty()));
    assert!(none.stacks.iter().all(|s| s.injected_flips.is_empty()));
    // Without flips the stand-in is exact at navigator time: every arm beats
    // or matches motion-blind on obliqueness on every stack.
    for s in &none.stacks {
        for arm in &s.arms {
            let (e, b) = (
                arm.e3pose.obliqueness_deg.expect("scored"),
                arm.motion_blind.obliqueness_deg.expect("scored"),
            );
            assert!(e <= b + 1e-9 || e < 3.0, "{e} vs {b}");
        }
    }
}
