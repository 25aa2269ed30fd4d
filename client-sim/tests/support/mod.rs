//! A stand-in pose server for the closed-loop tests: it knows the true head
//! pose, so what the scan and the study make of its answers can be checked.

use e3pose_client_sim::Trajectory;
use e3pose_client_sim::link::{Closed, LinkError, PoseLink};
use e3pose_core::Pose;
use e3pose_core::geometry::{StackPlan, prescribe};
use e3pose_proto::convert::{plane_to_wire, vec3};
use e3pose_proto::v1;

/// Answers each navigator with the true pose at its acquisition time; the
/// first navigator gets ERROR (no pose yet), as an untrained model would.
pub struct Oracle {
    pub trajectory: Trajectory,
    pub plan: StackPlan,
    /// The FOV centre of every navigator received, in order.
    pub fov_centres: Vec<[f64; 3]>,
}

impl PoseLink for Oracle {
    async fn open(
        &mut self,
        _: v1::StartSessionRequest,
    ) -> Result<v1::StartSessionResponse, LinkError> {
        Ok(v1::StartSessionResponse {
            session_id: "oracle".into(),
            model_id: "truth".into(),
            ..Default::default()
        })
    }

    async fn exchange(&mut self, nav: v1::Navigator) -> Result<v1::Prescription, LinkError> {
        // The navigator's FOV centre: the affine at the middle voxel index.
        let a = &nav.affine;
        let m: Vec<f64> = nav.dims.iter().map(|&d| (d as f64 - 1.0) / 2.0).collect();
        let c = [0, 1, 2]
            .map(|r| a[4 * r] * m[0] + a[4 * r + 1] * m[1] + a[4 * r + 2] * m[2] + a[4 * r + 3]);
        self.fov_centres.push(c);
        if nav.index == 0 {
            return Ok(v1::Prescription {
                session_id: nav.session_id,
                index: 0,
                status: v1::Status::Error as i32,
                reason: "no brain found".into(),
                ..Default::default()
            });
        }
        let pose: Pose = self
            .trajectory
            .pose_at(nav.acquisition_time_s)
            .expect("trajectory");
        let plane = prescribe(&pose, &self.plan.slices[nav.index as usize]);
        let r = pose.rotation.matrix();
        Ok(v1::Prescription {
            session_id: nav.session_id,
            index: nav.index,
            status: v1::Status::Ok as i32,
            pose: Some(v1::Pose {
                rotation: (0..3)
                    .flat_map(|i| (0..3).map(move |j| r[(i, j)]))
                    .collect(),
                translation: Some(vec3(&pose.translation)),
            }),
            next_plane: Some(plane_to_wire(&plane)),
            next_fov_centre: Some(vec3(&pose.translation)),
            ..Default::default()
        })
    }

    fn take_stray(&mut self) -> Vec<v1::Prescription> {
        Vec::new()
    }

    async fn close(&mut self) -> Result<Closed, LinkError> {
        Ok(Closed::default())
    }
}
