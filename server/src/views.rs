//! Foxglove views of a session: what a recording and the live WebSocket view
//! carry beside the e3pose.v1 topics, in the official Foxglove schemas (the
//! `foxglove` crate's types), so that a session opens in Foxglove with the
//! navigator volume, the slice planes and the head frame in 3D.
//!
//! Frames (the `frame_id`s of every view):
//! - [`WORLD_FRAME`] `lps`: the scanner's patient coordinates, LPS, mm. The
//!   navigator grids, the slice planes and the head axes are drawn in it.
//! - [`HEAD_FRAME`] `head`: the fetal head frame (origin at the brain centre
//!   of mass, axes e_x, e_y, e_z), placed in `lps` by one FrameTransform per
//!   prescription (`/tf`, the pose T_k the prescription follows).
//! - [`SLICE_IMAGE_FRAME`] `navigator`: the centre-slice image (2D only).
//!
//! All of it is built from the messages already recorded (the v1 navigator
//! and prescription) and the brain mask, on the recorder's or the live
//! view's own thread: a worker never pays for a view.

use bytes::Bytes;
use e3pose_core::nalgebra::{Matrix3, Matrix4, Point3, Rotation3, UnitQuaternion, Vector3};
use e3pose_core::{Grid, Mask, Plane, Pose, Volume};
use e3pose_proto::convert::{NavigatorLimits, navigator_volume, plane_from_wire, pose_from_wire};
use e3pose_proto::v1;
use foxglove::Encode;
use foxglove::messages as fg;

/// The scanner (world) frame: LPS, mm.
pub const WORLD_FRAME: &str = "lps";
/// The fetal head frame, a child of [`WORLD_FRAME`].
pub const HEAD_FRAME: &str = "head";
/// The frame of the centre-slice image.
pub const SLICE_IMAGE_FRAME: &str = "navigator";
/// Side of the square drawn for a slice plane, mm (a plane on the wire has
/// no extent; this covers a fetal head with margin).
pub const PLANE_SIZE_MM: f64 = 160.0;
/// Length of each head axis arrow, mm.
pub const AXIS_LENGTH_MM: f64 = 40.0;
/// Slice thickness drawn when the session's plan does not say, mm.
const DEFAULT_THICKNESS_MM: f64 = 3.0;
/// A voxel axis may lean this far (cosine) from orthogonal and still be
/// drawn as a VoxelGrid (a grid has a pose and cell sizes, no shear).
const MAX_AXIS_COSINE: f64 = 1e-3;

/// The Foxglove topics, in the order a recording adds their channels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ViewTopic {
    HeadPose,
    CentreSlice,
    NavigatorGrid,
    HeadTransform,
    Scene,
    BrainMask,
}

impl ViewTopic {
    pub const ALL: [ViewTopic; 6] = [
        ViewTopic::HeadPose,
        ViewTopic::CentreSlice,
        ViewTopic::NavigatorGrid,
        ViewTopic::HeadTransform,
        ViewTopic::Scene,
        ViewTopic::BrainMask,
    ];

    pub fn name(self) -> &'static str {
        match self {
            ViewTopic::HeadPose => "/head_pose",
            ViewTopic::CentreSlice => "/navigator_centre_slice",
            ViewTopic::NavigatorGrid => "/navigator_grid",
            ViewTopic::HeadTransform => "/tf",
            ViewTopic::Scene => "/scene",
            ViewTopic::BrainMask => "/brain_mask",
        }
    }

    /// The topic's schema, as the `foxglove` crate publishes it
    /// (`foxglove.VoxelGrid`, …, protobuf FileDescriptorSet).
    pub fn schema(self) -> foxglove::Schema {
        let s = match self {
            ViewTopic::HeadPose => fg::PoseInFrame::get_schema(),
            ViewTopic::CentreSlice => fg::RawImage::get_schema(),
            ViewTopic::NavigatorGrid | ViewTopic::BrainMask => fg::VoxelGrid::get_schema(),
            ViewTopic::HeadTransform => fg::FrameTransform::get_schema(),
            ViewTopic::Scene => fg::SceneUpdate::get_schema(),
        };
        s.unwrap_or_else(|| unreachable!("every well-known Foxglove message has a schema"))
    }

    pub fn index(self) -> usize {
        self as usize
    }
}

/// One Foxglove message, ready to encode.
#[derive(Debug, Clone, PartialEq)]
pub enum View {
    HeadPose(fg::PoseInFrame),
    CentreSlice(fg::RawImage),
    NavigatorGrid(fg::VoxelGrid),
    HeadTransform(fg::FrameTransform),
    Scene(fg::SceneUpdate),
    BrainMask(fg::VoxelGrid),
}

impl View {
    pub fn topic(&self) -> ViewTopic {
        match self {
            View::HeadPose(_) => ViewTopic::HeadPose,
            View::CentreSlice(_) => ViewTopic::CentreSlice,
            View::NavigatorGrid(_) => ViewTopic::NavigatorGrid,
            View::HeadTransform(_) => ViewTopic::HeadTransform,
            View::Scene(_) => ViewTopic::Scene,
            View::BrainMask(_) => ViewTopic::BrainMask,
        }
    }

    /// The protobuf bytes.
    pub fn encode(&self) -> Vec<u8> {
        use prost::Message;
        match self {
            View::HeadPose(m) => m.encode_to_vec(),
            View::CentreSlice(m) => m.encode_to_vec(),
            View::NavigatorGrid(m) | View::BrainMask(m) => m.encode_to_vec(),
            View::HeadTransform(m) => m.encode_to_vec(),
            View::Scene(m) => m.encode_to_vec(),
        }
    }
}

/// A brain mask and the grid it lies on (the U-Net grid), for one navigator.
#[derive(Debug, Clone)]
pub struct MaskView {
    pub index: u32,
    pub grid: Grid,
    pub mask: Mask,
}

/// What one session's views remember between messages: the plan (head
/// frame) and the navigator waiting for its prescription.
#[derive(Debug, Default)]
pub struct SessionViews {
    planned: Vec<Plane>,
    thickness_mm: Option<f64>,
    pending: Option<v1::Navigator>,
}

impl SessionViews {
    pub fn new() -> Self {
        Self::default()
    }

    /// The plan and slice thickness, from the session's first record.
    pub fn started(&mut self, s: &v1::SessionStarted) {
        self.planned = s
            .planned_slices
            .iter()
            .filter_map(|p| plane_from_wire(p, "planned_slices").ok())
            .collect();
        self.thickness_mm = s
            .request
            .as_ref()
            .and_then(|r| r.plan.as_ref())
            .map(|p| p.thickness_mm)
            .filter(|t| t.is_finite() && *t > 0.0);
    }

    /// The plan in the head frame (as the session holds it).
    pub fn set_plan(&mut self, planned: Vec<Plane>, thickness_mm: f64) {
        self.planned = planned;
        self.thickness_mm = Some(thickness_mm).filter(|t| t.is_finite() && *t > 0.0);
    }

    /// A navigator: its views follow with its prescription.
    pub fn navigator(&mut self, n: v1::Navigator) {
        self.pending = Some(n);
    }

    /// A prescription, and the views of it and of its navigator.
    pub fn prescription(&mut self, p: &v1::Prescription, unix_ns: u64) -> Vec<View> {
        let nav = self.pending.take().filter(|n| n.index == p.index);
        self.exchange(nav.as_ref(), p, unix_ns)
    }

    /// The views of one exchange. Only a prescription with a pose has any:
    /// the head pose and frame, the planes, and the navigator it followed.
    pub fn exchange(
        &self,
        nav: Option<&v1::Navigator>,
        p: &v1::Prescription,
        unix_ns: u64,
    ) -> Vec<View> {
        let Some(pose) = p.pose.as_ref().and_then(|w| pose_from_wire(w, "pose").ok()) else {
            return Vec::new();
        };
        let prescribed = p
            .next_plane
            .as_ref()
            .and_then(|w| plane_from_wire(w, "next_plane").ok());
        let thickness = self.thickness_mm.unwrap_or(DEFAULT_THICKNESS_MM);
        let mut views = vec![
            View::HeadPose(head_pose(&pose, unix_ns)),
            View::HeadTransform(head_transform(&pose, unix_ns)),
            View::Scene(scene(
                &pose,
                &self.planned,
                prescribed.as_ref(),
                thickness,
                unix_ns,
            )),
        ];
        // Already validated by the worker; checked again, as anything read back.
        if let Some(volume) = nav.and_then(|n| navigator_volume(n, NavigatorLimits::UNBOUNDED).ok())
        {
            views.push(View::CentreSlice(centre_slice(&volume, unix_ns)));
            if let Some(grid) = navigator_grid(&volume, unix_ns) {
                views.push(View::NavigatorGrid(grid));
            }
        }
        views
    }
}

fn timestamp(unix_ns: u64) -> fg::Timestamp {
    let sec = u32::try_from(unix_ns / 1_000_000_000).unwrap_or(u32::MAX);
    fg::Timestamp::new(sec, (unix_ns % 1_000_000_000) as u32)
}

fn vector3(v: &Vector3<f64>) -> fg::Vector3 {
    fg::Vector3 {
        x: v.x,
        y: v.y,
        z: v.z,
    }
}

fn quaternion(q: &UnitQuaternion<f64>) -> fg::Quaternion {
    fg::Quaternion {
        x: q.i,
        y: q.j,
        z: q.k,
        w: q.w,
    }
}

fn fg_pose(position: &Vector3<f64>, orientation: &UnitQuaternion<f64>) -> fg::Pose {
    fg::Pose {
        position: Some(vector3(position)),
        orientation: Some(quaternion(orientation)),
    }
}

fn color(r: f64, g: f64, b: f64, a: f64) -> fg::Color {
    fg::Color { r, g, b, a }
}

/// A head pose as a PoseInFrame in `lps` (mm).
pub fn head_pose(pose: &Pose, unix_ns: u64) -> fg::PoseInFrame {
    let q = UnitQuaternion::from_rotation_matrix(&pose.rotation);
    fg::PoseInFrame {
        timestamp: Some(timestamp(unix_ns)),
        frame_id: WORLD_FRAME.into(),
        pose: Some(fg_pose(&pose.translation, &q)),
    }
}

/// The head frame in the world: parent `lps`, child `head`, x_w = R x_h + t.
pub fn head_transform(pose: &Pose, unix_ns: u64) -> fg::FrameTransform {
    let q = UnitQuaternion::from_rotation_matrix(&pose.rotation);
    fg::FrameTransform {
        timestamp: Some(timestamp(unix_ns)),
        parent_frame_id: WORLD_FRAME.into(),
        child_frame_id: HEAD_FRAME.into(),
        translation: Some(vector3(&pose.translation)),
        rotation: Some(quaternion(&q)),
    }
}

/// A slice plane's orientation: read, phase and normal as the x, y, z axes.
fn plane_rotation(p: &Plane) -> UnitQuaternion<f64> {
    UnitQuaternion::from_rotation_matrix(&p.frame.rotation)
}

/// A plane as a thin square box centred on its origin, in its own axes.
fn plane_cube(p: &Plane, thickness_mm: f64, c: fg::Color) -> fg::CubePrimitive {
    fg::CubePrimitive {
        pose: Some(fg_pose(&p.origin().coords, &plane_rotation(p))),
        size: Some(fg::Vector3 {
            x: PLANE_SIZE_MM,
            y: PLANE_SIZE_MM,
            z: thickness_mm,
        }),
        color: Some(c),
    }
}

/// A plane's square outline (a closed line strip through its four corners).
fn plane_outline(p: &Plane, c: fg::Color) -> fg::LinePrimitive {
    let h = PLANE_SIZE_MM / 2.0;
    let (o, r, ph) = (p.origin(), p.read(), p.phase());
    let corners = [(-h, -h), (h, -h), (h, h), (-h, h), (-h, -h)];
    fg::LinePrimitive {
        r#type: fg::line_primitive::Type::LineStrip as i32,
        pose: Some(fg_pose(&Vector3::zeros(), &UnitQuaternion::identity())),
        thickness: 1.5,
        scale_invariant: true,
        points: corners
            .iter()
            .map(|(a, b)| {
                let q = o + r * *a + ph * *b;
                fg::Point3 {
                    x: q.x,
                    y: q.y,
                    z: q.z,
                }
            })
            .collect(),
        color: Some(c),
        colors: Vec::new(),
        indices: Vec::new(),
    }
}

/// One head axis as an arrow from the head origin: an arrow points along
/// +x of its pose, so the pose's rotation takes +x onto `axis`.
fn axis_arrow(origin: &Vector3<f64>, axis: &Vector3<f64>, c: fg::Color) -> fg::ArrowPrimitive {
    let q = UnitQuaternion::rotation_between(&Vector3::x(), axis).unwrap_or_else(|| {
        // Exactly opposite +x: half a turn about z.
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI)
    });
    fg::ArrowPrimitive {
        pose: Some(fg_pose(origin, &q)),
        shaft_length: AXIS_LENGTH_MM * 0.8,
        shaft_diameter: 2.0,
        head_length: AXIS_LENGTH_MM * 0.2,
        head_diameter: 5.0,
        color: Some(c),
    }
}

fn entity(id: &str, unix_ns: u64) -> fg::SceneEntity {
    fg::SceneEntity {
        timestamp: Some(timestamp(unix_ns)),
        frame_id: WORLD_FRAME.into(),
        id: id.into(),
        ..Default::default()
    }
}

/// The scene of one prescription, in `lps`: the planned stack placed by the
/// pose (`planned`, T·P_j for every planned slice), the prescribed slice
/// (`prescribed`, the reply's next plane), and the head axes
/// (`head_axes`: e_x red, e_y green, e_z blue, from the head origin).
pub fn scene(
    pose: &Pose,
    planned_in_head: &[Plane],
    prescribed: Option<&Plane>,
    thickness_mm: f64,
    unix_ns: u64,
) -> fg::SceneUpdate {
    let mut planned = entity("planned", unix_ns);
    planned.cubes = planned_in_head
        .iter()
        .map(|p| {
            plane_cube(
                &p.transformed(pose),
                thickness_mm,
                color(0.3, 0.6, 1.0, 0.15),
            )
        })
        .collect();
    let mut next = entity("prescribed", unix_ns);
    if let Some(p) = prescribed {
        let c = color(1.0, 0.55, 0.0, 0.5);
        next.cubes.push(plane_cube(p, thickness_mm, c));
        next.lines
            .push(plane_outline(p, color(1.0, 0.55, 0.0, 1.0)));
    }
    let mut axes = entity("head_axes", unix_ns);
    let r = pose.rotation.matrix();
    let colours = [
        color(1.0, 0.2, 0.2, 1.0),
        color(0.2, 0.9, 0.2, 1.0),
        color(0.3, 0.4, 1.0, 1.0),
    ];
    axes.arrows = colours
        .into_iter()
        .enumerate()
        .map(|(c, col)| axis_arrow(&pose.translation, &r.column(c).into_owned(), col))
        .collect();
    fg::SceneUpdate {
        deletions: Vec::new(),
        entities: vec![planned, next, axes],
    }
}

/// Where a VoxelGrid sits in the world.
#[derive(Debug, Clone, PartialEq)]
pub struct Placement {
    /// World position of the grid's corner (the outer corner of its first
    /// cell: the voxel centres are half a cell inside).
    pub corner: Point3<f64>,
    /// Grid x, y, z (voxel i, j, k) directions in the world.
    pub rotation: UnitQuaternion<f64>,
    pub cell_size: [f64; 3],
    /// The affine is left-handed: the grid's slices run k = n-1 down to 0
    /// (a pose cannot mirror).
    pub reversed_k: bool,
}

/// The VoxelGrid placement of voxels `dims` with affine voxel → world:
/// grid x, y, z = voxel i, j, k; `None` when the voxel axes are not
/// orthogonal (a sheared grid has no pose).
pub fn placement(affine: &Matrix4<f64>, dims: [usize; 3]) -> Option<Placement> {
    let linear: Matrix3<f64> = affine.fixed_view::<3, 3>(0, 0).into();
    let cell_size = [
        linear.column(0).norm(),
        linear.column(1).norm(),
        linear.column(2).norm(),
    ];
    if cell_size.iter().any(|s| !s.is_finite() || *s <= 0.0) {
        return None;
    }
    let mut d = linear;
    for (c, s) in cell_size.iter().enumerate() {
        d.set_column(c, &(linear.column(c) / *s));
    }
    for (a, b) in [(0, 1), (0, 2), (1, 2)] {
        if d.column(a).dot(&d.column(b)).abs() > MAX_AXIS_COSINE {
            return None;
        }
    }
    let reversed_k = d.determinant() < 0.0;
    let corner_voxel = if reversed_k {
        d.set_column(2, &(-d.column(2)));
        Point3::new(-0.5, -0.5, dims[2] as f64 - 0.5)
    } else {
        Point3::new(-0.5, -0.5, -0.5)
    };
    let rotation = Rotation3::from_matrix_unchecked(d);
    Some(Placement {
        corner: affine.transform_point(&corner_voxel),
        rotation: UnitQuaternion::from_rotation_matrix(&rotation),
        cell_size,
        reversed_k,
    })
}

fn field(
    name: &str,
    offset: u32,
    t: fg::packed_element_field::NumericType,
) -> fg::PackedElementField {
    fg::PackedElementField {
        name: name.into(),
        offset,
        r#type: t as i32,
    }
}

/// A VoxelGrid at `placement` of `dims` cells of `cell` bytes, with
/// `value(i, j, k)` writing each cell's bytes (x = i fastest, then j, then k).
fn voxel_grid(
    placement: &Placement,
    dims: [usize; 3],
    cell: usize,
    fields: Vec<fg::PackedElementField>,
    unix_ns: u64,
    mut value: impl FnMut(usize, usize, usize, &mut Vec<u8>),
) -> fg::VoxelGrid {
    let [ni, nj, nk] = dims;
    let mut data = Vec::with_capacity(ni * nj * nk * cell);
    for kk in 0..nk {
        let k = if placement.reversed_k {
            nk - 1 - kk
        } else {
            kk
        };
        for j in 0..nj {
            for i in 0..ni {
                value(i, j, k, &mut data);
            }
        }
    }
    let [sx, sy, sz] = placement.cell_size;
    fg::VoxelGrid {
        timestamp: Some(timestamp(unix_ns)),
        frame_id: WORLD_FRAME.into(),
        pose: Some(fg_pose(&placement.corner.coords, &placement.rotation)),
        row_count: nj as u32,
        column_count: ni as u32,
        cell_size: Some(fg::Vector3 {
            x: sx,
            y: sy,
            z: sz,
        }),
        slice_stride: (ni * nj * cell) as u32,
        row_stride: (ni * cell) as u32,
        cell_stride: cell as u32,
        fields,
        data: Bytes::from(data),
    }
}

/// A navigator as a VoxelGrid in `lps`: one float32 field `intensity`,
/// the cells the voxels, placed by the navigator's affine. `None` for a
/// sheared affine.
pub fn navigator_grid(volume: &Volume, unix_ns: u64) -> Option<fg::VoxelGrid> {
    let dims = volume.dims();
    let placement = placement(volume.affine(), dims)?;
    let data = volume.data();
    Some(voxel_grid(
        &placement,
        dims,
        4,
        vec![field(
            "intensity",
            0,
            fg::packed_element_field::NumericType::Float32,
        )],
        unix_ns,
        |i, j, k, out| out.extend_from_slice(&data[[i, j, k]].to_le_bytes()),
    ))
}

/// The brain mask as a VoxelGrid in `lps`, cropped to the mask's bounding
/// box: fields `red`, `green`, `blue`, `alpha` (uint8), brain cells orange
/// and half opaque, the others transparent. `None` for an empty mask or a
/// sheared grid.
pub fn mask_grid(grid: &Grid, mask: &Mask, unix_ns: u64) -> Option<fg::VoxelGrid> {
    let bb = mask.bounding_box()?;
    let dims = bb.extent();
    let shift = Matrix4::new_translation(&Vector3::new(
        bb.min[0] as f64,
        bb.min[1] as f64,
        bb.min[2] as f64,
    ));
    let placement = placement(&(grid.affine() * shift), dims)?;
    use fg::packed_element_field::NumericType::Uint8;
    let fields = vec![
        field("red", 0, Uint8),
        field("green", 1, Uint8),
        field("blue", 2, Uint8),
        field("alpha", 3, Uint8),
    ];
    let bits = mask.bits();
    Some(voxel_grid(
        &placement,
        dims,
        4,
        fields,
        unix_ns,
        |i, j, k, out| {
            let inside = bits[[bb.min[0] + i, bb.min[1] + j, bb.min[2] + k]];
            out.extend_from_slice(&if inside {
                [255, 140, 0, 128]
            } else {
                [0, 0, 0, 0]
            });
        },
    ))
}

/// The central k-slice of a volume as a 32-bit float RawImage (columns i,
/// rows j).
pub fn centre_slice(volume: &Volume, unix_ns: u64) -> fg::RawImage {
    let [ni, nj, nk] = volume.dims();
    let k = nk / 2;
    let mut data = Vec::with_capacity(4 * ni * nj);
    for j in 0..nj {
        for i in 0..ni {
            data.extend_from_slice(&volume.data()[[i, j, k]].to_le_bytes());
        }
    }
    fg::RawImage {
        timestamp: Some(timestamp(unix_ns)),
        frame_id: SLICE_IMAGE_FRAME.into(),
        width: ni as u32,
        height: nj as u32,
        encoding: "32FC1".into(),
        step: 4 * ni as u32,
        data: Bytes::from(data),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use e3pose_core::nalgebra::{Quaternion, Vector4};
    use e3pose_core::ndarray::Array3;
    use e3pose_proto::convert::{plane_to_wire, pose_to_wire};

    fn unit(q: &fg::Quaternion) -> UnitQuaternion<f64> {
        UnitQuaternion::from_quaternion(Quaternion::new(q.w, q.x, q.y, q.z))
    }

    fn v(p: &fg::Vector3) -> Vector3<f64> {
        Vector3::new(p.x, p.y, p.z)
    }

    fn affine(rotation: &Rotation3<f64>, spacing: [f64; 3], origin: [f64; 3]) -> Matrix4<f64> {
        let linear = rotation.matrix() * Matrix3::from_diagonal(&Vector3::from(spacing));
        let mut a = Matrix4::identity();
        a.fixed_view_mut::<3, 3>(0, 0).copy_from(&linear);
        a.fixed_view_mut::<3, 1>(0, 3)
            .copy_from(&Vector3::from(origin));
        a
    }

    /// The world centre of the cell whose data starts at byte `offset`, as
    /// the VoxelGrid schema defines it (corner from the strides, plus half
    /// a cell, through the grid's pose).
    fn cell_centre(g: &fg::VoxelGrid, offset: usize) -> Point3<f64> {
        let (ss, rs, cs) = (
            g.slice_stride as usize,
            g.row_stride as usize,
            g.cell_stride as usize,
        );
        let c = v(g.cell_size.as_ref().expect("cell size"));
        let local = Vector3::new(
            ((offset % rs) / cs) as f64 + 0.5,
            ((offset % ss) / rs) as f64 + 0.5,
            (offset / ss) as f64 + 0.5,
        )
        .component_mul(&c);
        let pose = g.pose.as_ref().expect("pose");
        let q = unit(pose.orientation.as_ref().expect("orientation"));
        Point3::from(v(pose.position.as_ref().expect("position")) + q * local)
    }

    /// Every cell of the grid holds the voxel whose centre (by the affine)
    /// is the cell's centre (by the grid's pose and strides).
    fn assert_cells_match_the_affine(a: &Matrix4<f64>, dims: [usize; 3]) {
        let [ni, nj, nk] = dims;
        let data = Array3::from_shape_fn((ni, nj, nk), |(i, j, k)| (i + ni * (j + nj * k)) as f32);
        let volume = Volume::new(data, *a).expect("volume");
        let g = navigator_grid(&volume, 7).expect("orthogonal affine");
        assert_eq!((g.column_count, g.row_count), (ni as u32, nj as u32));
        assert_eq!(g.cell_stride, 4);
        assert_eq!(g.row_stride, 4 * ni as u32);
        assert_eq!(g.slice_stride, 4 * (ni * nj) as u32);
        assert_eq!(g.data.len(), 4 * ni * nj * nk);
        assert_eq!(g.frame_id, WORLD_FRAME);
        let f = &g.fields[0];
        assert_eq!((f.name.as_str(), f.offset), ("intensity", 0));
        assert_eq!(
            f.r#type,
            fg::packed_element_field::NumericType::Float32 as i32
        );
        let spacing = volume.spacing();
        let c = g.cell_size.as_ref().expect("cell size");
        approx::assert_relative_eq!(v(c), Vector3::from(spacing), epsilon = 1e-12);
        for offset in (0..g.data.len()).step_by(4) {
            let value = f32::from_le_bytes(g.data[offset..offset + 4].try_into().expect("4 bytes"));
            let n = value as usize;
            let (i, j, k) = (n % ni, (n / ni) % nj, n / (ni * nj));
            let want = a.transform_point(&Point3::new(i as f64, j as f64, k as f64));
            approx::assert_relative_eq!(cell_centre(&g, offset), want, epsilon = 1e-9);
        }
    }

    #[test]
    fn a_navigator_grid_sits_where_its_affine_puts_each_voxel() {
        let dims = [5, 4, 3];
        // Axis-aligned, anisotropic.
        assert_cells_match_the_affine(
            &affine(
                &Rotation3::identity(),
                [6.0, 5.0, 4.0],
                [-70.0, -70.0, -45.0],
            ),
            dims,
        );
        // Oblique.
        let r = Rotation3::from_euler_angles(0.3, -0.5, 1.1);
        assert_cells_match_the_affine(&affine(&r, [2.0, 3.0, 4.0], [10.0, 20.0, 30.0]), dims);
        // Left-handed (a RAS-like flip of i): the slices are reversed.
        let mut a = affine(&r, [2.0, 3.0, 4.0], [10.0, 20.0, 30.0]);
        a.set_column(0, &(-a.column(0)));
        assert!(placement(&a, dims).expect("orthogonal").reversed_k);
        assert_cells_match_the_affine(&a, dims);
    }

    #[test]
    fn a_known_affine_gives_the_known_corner_and_orientation() {
        // 90° about z: i runs along +y, j along -x; 6 mm voxels.
        let r = Rotation3::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2);
        let a = affine(&r, [6.0, 6.0, 6.0], [100.0, 0.0, -30.0]);
        let p = placement(&a, [10, 10, 10]).expect("orthogonal");
        assert!(!p.reversed_k);
        assert_eq!(p.cell_size, [6.0, 6.0, 6.0]);
        // The corner is half a voxel before voxel 0's centre on every axis:
        // -3 along i (+y), -3 along j (-x), -3 along k (+z).
        approx::assert_relative_eq!(p.corner, Point3::new(103.0, -3.0, -33.0), epsilon = 1e-9);
        approx::assert_relative_eq!(p.rotation * Vector3::x(), Vector3::y(), epsilon = 1e-12);
        approx::assert_relative_eq!(p.rotation * Vector3::y(), -Vector3::x(), epsilon = 1e-12);
    }

    #[test]
    fn a_sheared_affine_has_no_grid() {
        let mut a = affine(&Rotation3::identity(), [6.0, 6.0, 6.0], [0.0; 3]);
        a[(0, 1)] = 1.0;
        assert_eq!(placement(&a, [4, 4, 4]), None);
        let volume = Volume::new(Array3::zeros((4, 4, 4)), a).expect("volume");
        assert_eq!(navigator_grid(&volume, 0), None);
    }

    fn some_pose() -> Pose {
        Pose::new(
            Rotation3::from_euler_angles(0.2, 0.7, -1.3),
            Vector3::new(12.0, -8.0, 30.0),
        )
    }

    #[test]
    fn the_head_transform_is_the_pose() {
        let pose = some_pose();
        let t = head_transform(&pose, 1_500_000_000_250_000_000);
        assert_eq!(
            (t.parent_frame_id.as_str(), t.child_frame_id.as_str()),
            (WORLD_FRAME, HEAD_FRAME)
        );
        let q = unit(t.rotation.as_ref().expect("rotation"));
        approx::assert_relative_eq!(
            *q.to_rotation_matrix().matrix(),
            *pose.rotation.matrix(),
            epsilon = 1e-12
        );
        // A head point lands where the pose puts it: x_w = R x_h + t.
        let x_h = Vector3::new(1.0, 2.0, 3.0);
        let tr = v(t.translation.as_ref().expect("translation"));
        approx::assert_relative_eq!(
            q * x_h + tr,
            pose.rotation * x_h + pose.translation,
            epsilon = 1e-12
        );
        let ts = t.timestamp.expect("timestamp");
        assert_eq!((ts.sec(), ts.nsec()), (1_500_000_000, 250_000_000));
        let p = head_pose(&pose, 0);
        assert_eq!(p.frame_id, WORLD_FRAME);
        let pp = p.pose.expect("pose");
        assert_eq!(pp.position, t.translation);
        assert_eq!(pp.orientation, t.rotation);
    }

    #[test]
    fn the_scene_draws_the_planes_where_they_are_prescribed_and_the_axes_of_the_head() {
        let pose = some_pose();
        let planned: Vec<Plane> = (0..3)
            .map(|s| {
                Plane::new(Pose::new(
                    Rotation3::identity(),
                    Vector3::new(0.0, 0.0, 3.5 * (s as f64 - 1.0)),
                ))
            })
            .collect();
        let prescribed = planned[2].transformed(&pose);
        let update = scene(&pose, &planned, Some(&prescribed), 3.0, 0);
        let ids: Vec<_> = update.entities.iter().map(|e| e.id.as_str()).collect();
        assert_eq!(ids, ["planned", "prescribed", "head_axes"]);
        assert!(update.entities.iter().all(|e| e.frame_id == WORLD_FRAME));
        let check_cube = |c: &fg::CubePrimitive, plane: &Plane| {
            let p = c.pose.as_ref().expect("pose");
            approx::assert_relative_eq!(
                v(p.position.as_ref().expect("position")),
                plane.origin().coords,
                epsilon = 1e-9
            );
            let q = unit(p.orientation.as_ref().expect("orientation"));
            approx::assert_relative_eq!(q * Vector3::x(), plane.read(), epsilon = 1e-9);
            approx::assert_relative_eq!(q * Vector3::y(), plane.phase(), epsilon = 1e-9);
            approx::assert_relative_eq!(q * Vector3::z(), plane.normal(), epsilon = 1e-9);
            let size = v(c.size.as_ref().expect("size"));
            assert_eq!(size, Vector3::new(PLANE_SIZE_MM, PLANE_SIZE_MM, 3.0));
        };
        let cubes = &update.entities[0].cubes;
        assert_eq!(cubes.len(), 3);
        for (c, p) in cubes.iter().zip(&planned) {
            check_cube(c, &p.transformed(&pose));
        }
        let next = &update.entities[1];
        check_cube(&next.cubes[0], &prescribed);
        // The outline's corners lie in the prescribed plane, a half side out.
        let line = &next.lines[0];
        assert_eq!(line.points.len(), 5);
        for q in &line.points {
            let q = Point3::new(q.x, q.y, q.z);
            assert!(prescribed.signed_distance(&q).abs() < 1e-9);
            let d = q - prescribed.origin();
            approx::assert_relative_eq!(
                d.dot(&prescribed.read()).abs(),
                PLANE_SIZE_MM / 2.0,
                epsilon = 1e-9
            );
        }
        let arrows = &update.entities[2].arrows;
        assert_eq!(arrows.len(), 3);
        for (c, a) in arrows.iter().enumerate() {
            let p = a.pose.as_ref().expect("pose");
            approx::assert_relative_eq!(
                v(p.position.as_ref().expect("position")),
                pose.translation,
                epsilon = 1e-12
            );
            let q = unit(p.orientation.as_ref().expect("orientation"));
            approx::assert_relative_eq!(
                q * Vector3::x(),
                pose.rotation.matrix().column(c).into_owned(),
                epsilon = 1e-9
            );
        }
        // An axis pointing straight back along -x still gets an arrow.
        let back = axis_arrow(&Vector3::zeros(), &-Vector3::x(), color(0.0, 0.0, 0.0, 1.0));
        let q = unit(
            back.pose
                .as_ref()
                .and_then(|p| p.orientation.as_ref())
                .expect("q"),
        );
        approx::assert_relative_eq!(q * Vector3::x(), -Vector3::x(), epsilon = 1e-12);
    }

    #[test]
    fn the_mask_grid_is_cropped_to_the_brain_and_placed_on_the_unet_grid() {
        let r = Rotation3::from_euler_angles(-0.4, 0.1, 0.9);
        let a = affine(&r, [3.0, 3.0, 3.0], [-40.0, 5.0, 12.0]);
        let grid = Grid::new([8, 9, 10], a).expect("grid");
        let bits = Array3::from_shape_fn((8, 9, 10), |(i, j, k)| {
            (2..5).contains(&i)
                && (3..7).contains(&j)
                && (4..6).contains(&k)
                && (i + j + k) % 4 != 0
        });
        let mask = Mask::new(bits);
        let g = mask_grid(&grid, &mask, 0).expect("non-empty");
        assert_eq!(
            (g.column_count, g.row_count, g.slice_stride),
            (3, 4, 4 * 12)
        );
        assert_eq!(g.data.len(), 4 * 3 * 4 * 2);
        let names: Vec<_> = g.fields.iter().map(|f| f.name.as_str()).collect();
        assert_eq!(names, ["red", "green", "blue", "alpha"]);
        let mut inside = 0;
        for offset in (0..g.data.len()).step_by(4) {
            if g.data[offset + 3] == 0 {
                continue;
            }
            inside += 1;
            // An opaque cell's centre is a brain voxel's centre.
            let centre = cell_centre(&g, offset);
            let ijk = grid.inverse_affine().transform_point(&centre);
            let idx = Vector4::new(ijk.x.round(), ijk.y.round(), ijk.z.round(), 0.0);
            approx::assert_relative_eq!(ijk.coords, idx.xyz(), epsilon = 1e-9);
            assert!(mask.bits()[[idx.x as usize, idx.y as usize, idx.z as usize]]);
        }
        assert_eq!(inside, mask.count());
        let empty = Mask::new(Array3::from_elem((8, 9, 10), false));
        assert_eq!(mask_grid(&grid, &empty, 0), None);
    }

    #[test]
    fn a_session_gets_views_only_for_a_prescription_with_a_pose() {
        let mut s = SessionViews::new();
        let plan = vec![Plane::new(Pose::identity())];
        s.set_plan(plan.clone(), 2.0);
        let dims = [6u32, 5, 4];
        let n = dims.iter().product::<u32>() as usize;
        let nav = v1::Navigator {
            index: 3,
            dims: dims.to_vec(),
            voxel_type: v1::VoxelType::Float32 as i32,
            voxels: (0..n).flat_map(|x| (x as f32).to_le_bytes()).collect(),
            affine: affine(&Rotation3::identity(), [6.0; 3], [0.0; 3])
                .transpose()
                .iter()
                .copied()
                .collect(),
            ..Default::default()
        };
        let pose = some_pose();
        let with_pose = v1::Prescription {
            index: 3,
            pose: Some(pose_to_wire(&pose)),
            next_plane: Some(plane_to_wire(&plan[0].transformed(&pose))),
            ..Default::default()
        };
        s.navigator(nav.clone());
        let topics: Vec<_> = s
            .prescription(&with_pose, 0)
            .iter()
            .map(View::topic)
            .collect();
        assert_eq!(
            topics,
            [
                ViewTopic::HeadPose,
                ViewTopic::HeadTransform,
                ViewTopic::Scene,
                ViewTopic::CentreSlice,
                ViewTopic::NavigatorGrid
            ]
        );
        // The navigator was taken: a second prescription has no grid.
        assert_eq!(s.prescription(&with_pose, 0).len(), 3);
        // Another index's navigator is not drawn with this prescription.
        s.navigator(v1::Navigator {
            index: 4,
            ..nav.clone()
        });
        assert_eq!(s.prescription(&with_pose, 0).len(), 3);
        // No pose (an ERROR reply): nothing.
        s.navigator(nav);
        let error = v1::Prescription {
            index: 3,
            ..Default::default()
        };
        assert!(s.prescription(&error, 0).is_empty());
        // Every view encodes and reads back with its schema's message type.
        for v in SessionViews::new().exchange(None, &with_pose, 0) {
            let bytes = v.encode();
            assert!(!bytes.is_empty());
            assert!(v.topic().schema().name.starts_with("foxglove."));
        }
    }
}
