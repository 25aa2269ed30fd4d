//! Dashboard room: the picture of one exchange. Three scanner-aligned
//! slices (axial, coronal, sagittal, in LPS) through the brain centre,
//! resampled to small 8-bit images, with the brain-mask outline and the
//! estimated head axes projected into each view.
//!
//! This runs on the dashboard's own thread, never on a worker before its
//! reply, and only while a dashboard is watching.

use e3pose_core::mask::Mask;
use e3pose_core::nalgebra::{Point3, Vector3};
use e3pose_core::{Grid, Pose, Volume};
use serde::Serialize;

/// Longest side of a view, pixels: enough to see the head on a navigator
/// (4–6 mm voxels over ~320 mm), small enough to stream every 3 s.
pub const MAX_VIEW_PIXELS: usize = 128;
/// Length of a drawn head axis, mm.
pub const AXIS_LENGTH_MM: f64 = 40.0;

/// One view's orientation: world directions of screen-right and
/// screen-down, and the patient direction at each screen edge (left,
/// right, top, bottom), in radiological display convention.
struct Orientation {
    name: &'static str,
    right: Vector3<f64>,
    down: Vector3<f64>,
    edges: [&'static str; 4],
}

fn orientations() -> [Orientation; 3] {
    // LPS: +x = patient left, +y = posterior, +z = superior.
    let (l, p, s) = (Vector3::x(), Vector3::y(), Vector3::z());
    [
        Orientation {
            name: "axial",
            right: l,
            down: p,
            edges: ["R", "L", "A", "P"],
        },
        Orientation {
            name: "coronal",
            right: l,
            down: -s,
            edges: ["R", "L", "S", "I"],
        },
        Orientation {
            name: "sagittal",
            right: p,
            down: -s,
            edges: ["A", "P", "S", "I"],
        },
    ]
}

/// One resampled slice and what is drawn over it.
#[derive(Debug, Clone, Serialize)]
pub struct View {
    pub name: &'static str,
    pub width: usize,
    pub height: usize,
    pub pixel_mm: f64,
    /// Patient direction at the left, right, top and bottom edges.
    pub edges: [&'static str; 4],
    /// Row-major intensities, 0..=255 (outside the navigator: 0).
    #[serde(serialize_with = "base64_bytes")]
    pub gray: Vec<u8>,
    /// Row-major, 1 on the brain mask's boundary in this slice.
    #[serde(serialize_with = "base64_bytes")]
    pub outline: Vec<u8>,
    /// The slice's world position along its normal (mm, LPS).
    pub depth_mm: f64,
    /// The head origin (brain centre) in pixel coordinates, when a pose is known.
    pub head_px: Option<[f64; 2]>,
    /// e_x, e_y, e_z of the pose projected into the view: pixel offsets of
    /// an AXIS_LENGTH_MM arrow from `head_px`.
    pub axes_px: Option<[[f64; 2]; 3]>,
}

/// The three views of one navigator.
#[derive(Debug, Clone, Serialize)]
pub struct Snapshot {
    /// Where the three planes cross (LPS mm).
    pub centre_mm: [f64; 3],
    /// "brain centre" or "FOV centre" (no brain was found).
    pub centred_on: &'static str,
    pub axis_length_mm: f64,
    pub views: Vec<View>,
}

fn base64_bytes<S: serde::Serializer>(bytes: &[u8], s: S) -> Result<S::Ok, S::Error> {
    use base64::Engine;
    s.serialize_str(&base64::engine::general_purpose::STANDARD.encode(bytes))
}

/// The brain mask and the grid it lives on (the U-Net grid).
#[derive(Debug, Clone, Copy)]
pub struct MaskOnGrid<'a> {
    pub mask: &'a Mask,
    pub grid: &'a Grid,
}

/// Builds the three views. `mask` and `pose` are optional (an exchange
/// without an estimate still shows its navigator).
pub fn build(volume: &Volume, mask: Option<MaskOnGrid<'_>>, pose: Option<&Pose>) -> Snapshot {
    let grid = volume.grid();
    let fov_centre = grid.centre();
    let pose = pose.filter(|p| {
        p.translation.iter().all(|v| v.is_finite())
            && p.rotation.matrix().iter().all(|v| v.is_finite())
    });
    let (centre, centred_on) = match pose {
        Some(p) => (Point3::from(p.translation), "brain centre"),
        None => (fov_centre, "FOV centre"),
    };
    let (field_mm, finest_mm) = field_of_view(grid);
    let side = ((field_mm / finest_mm).ceil() as usize).clamp(1, MAX_VIEW_PIXELS);
    let pixel_mm = field_mm / side as f64;

    let mut views: Vec<View> = orientations()
        .into_iter()
        .map(|o| {
            let normal = o.right.cross(&o.down);
            // The plane passes through the brain centre; the window is
            // centred on the FOV, so the whole navigator stays in view.
            let depth = centre.coords.dot(&normal);
            let origin = fov_centre + normal * (depth - fov_centre.coords.dot(&normal));
            sample_view(volume, mask, pose, &o, origin, side, pixel_mm, depth)
        })
        .collect();
    to_gray(&mut views, volume);
    Snapshot {
        centre_mm: [centre.x, centre.y, centre.z],
        centred_on,
        axis_length_mm: AXIS_LENGTH_MM,
        views,
    }
}

/// The side of the square window that holds the whole navigator in any
/// of the three views (its largest world extent), and its finest spacing.
fn field_of_view(grid: &Grid) -> (f64, f64) {
    let d = grid.dims();
    let mut lo = Vector3::repeat(f64::INFINITY);
    let mut hi = Vector3::repeat(f64::NEG_INFINITY);
    for corner in 0..8 {
        let pick = |bit: usize, n: usize| {
            if corner >> bit & 1 == 1 {
                n as f64 - 0.5
            } else {
                -0.5
            }
        };
        let w = grid.voxel_to_world(Point3::new(pick(0, d[0]), pick(1, d[1]), pick(2, d[2])));
        lo = lo.inf(&w.coords);
        hi = hi.sup(&w.coords);
    }
    let field = (hi - lo).max();
    let finest = grid.spacing().into_iter().fold(f64::INFINITY, f64::min);
    if field.is_finite() && field > 0.0 && finest.is_finite() && finest > 0.0 {
        (field, finest)
    } else {
        (1.0, 1.0)
    }
}

/// Raw samples go into `gray` as f32 bits for now; `to_gray` maps them.
#[allow(clippy::too_many_arguments)]
fn sample_view(
    volume: &Volume,
    mask: Option<MaskOnGrid<'_>>,
    pose: Option<&Pose>,
    o: &Orientation,
    origin: Point3<f64>,
    side: usize,
    pixel_mm: f64,
    depth_mm: f64,
) -> View {
    let half = side as f64 / 2.0;
    let at = |c: f64, r: f64| -> Point3<f64> {
        origin + o.right * ((c + 0.5 - half) * pixel_mm) + o.down * ((r + 0.5 - half) * pixel_mm)
    };
    let mut values = Vec::with_capacity(side * side);
    let mut inside = vec![false; side * side];
    for r in 0..side {
        for c in 0..side {
            let w = at(c as f64, r as f64);
            values.push(trilinear(volume, w).unwrap_or(f32::NAN));
            if let Some(m) = mask {
                inside[r * side + c] = mask_at(m, w);
            }
        }
    }
    let outline = outline(&inside, side);
    let to_px = |w: &Vector3<f64>| -> [f64; 2] {
        let d = w - origin.coords;
        [
            d.dot(&o.right) / pixel_mm + half,
            d.dot(&o.down) / pixel_mm + half,
        ]
    };
    let head_px = pose.map(|p| to_px(&p.translation));
    let axes_px = pose.map(|p| {
        let m = p.rotation.matrix();
        let arrow = |i: usize| {
            let e = m.column(i).into_owned() * (AXIS_LENGTH_MM / pixel_mm);
            [e.dot(&o.right), e.dot(&o.down)]
        };
        [arrow(0), arrow(1), arrow(2)]
    });
    View {
        name: o.name,
        width: side,
        height: side,
        pixel_mm,
        edges: o.edges,
        gray: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        outline,
        depth_mm,
        head_px,
        axes_px,
    }
}

/// Trilinear interpolation at a world point; `None` outside the navigator.
fn trilinear(volume: &Volume, world: Point3<f64>) -> Option<f32> {
    let p = volume.world_to_voxel(world);
    let data = volume.data();
    let d = volume.dims();
    let mut base = [0usize; 3];
    let mut frac = [0f64; 3];
    for a in 0..3 {
        let x = p[a];
        let n = d[a] as f64;
        if !(x >= -0.5 && x <= n - 0.5) {
            return None;
        }
        let x = x.clamp(0.0, n - 1.0);
        let f = x.floor();
        base[a] = f as usize;
        frac[a] = x - f;
    }
    let mut sum = 0.0;
    for corner in 0..8 {
        let mut w = 1.0;
        let mut idx = [0usize; 3];
        for a in 0..3 {
            let up = corner >> a & 1 == 1;
            idx[a] = (base[a] + usize::from(up)).min(d[a] - 1);
            w *= if up { frac[a] } else { 1.0 - frac[a] };
        }
        if w > 0.0 {
            let v = data[idx];
            sum += w * if v.is_finite() { v as f64 } else { 0.0 };
        }
    }
    Some(sum as f32)
}

fn mask_at(m: MaskOnGrid<'_>, world: Point3<f64>) -> bool {
    let p = m.grid.world_to_voxel(world);
    let d = m.mask.dims();
    let mut idx = [0usize; 3];
    for a in 0..3 {
        let x = p[a].round();
        if !(x >= 0.0 && x < d[a] as f64) {
            return false;
        }
        idx[a] = x as usize;
    }
    m.mask.bits()[idx]
}

/// Mask pixels with a 4-neighbour outside the mask (or on the image edge).
fn outline(inside: &[bool], side: usize) -> Vec<u8> {
    let at = |r: isize, c: isize| {
        r >= 0
            && c >= 0
            && (r as usize) < side
            && (c as usize) < side
            && inside[r as usize * side + c as usize]
    };
    let mut out = vec![0u8; side * side];
    for r in 0..side as isize {
        for c in 0..side as isize {
            if at(r, c) && !(at(r - 1, c) && at(r + 1, c) && at(r, c - 1) && at(r, c + 1)) {
                out[r as usize * side + c as usize] = 1;
            }
        }
    }
    out
}

/// Maps the raw samples of all views to 0..=255 with one window: the
/// navigator's minimum to the 99.5th percentile of the sampled values
/// (a few bright voxels, e.g. fluid, would otherwise darken the brain).
fn to_gray(views: &mut [View], volume: &Volume) {
    let raw = |v: &View| -> Vec<f32> {
        v.gray
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect()
    };
    let samples: Vec<Vec<f32>> = views.iter().map(raw).collect();
    let mut finite: Vec<f32> = samples
        .iter()
        .flatten()
        .copied()
        .filter(|v| v.is_finite())
        .collect();
    let (lo, _) = volume.min_max();
    let hi = if finite.is_empty() {
        lo + 1.0
    } else {
        let k = ((finite.len() - 1) as f64 * 0.995) as usize;
        *finite.select_nth_unstable_by(k, f32::total_cmp).1
    };
    let lo = if lo.is_finite() { lo } else { 0.0 };
    let span = if hi > lo { hi - lo } else { 1.0 };
    for (view, s) in views.iter_mut().zip(samples) {
        view.gray = s
            .into_iter()
            .map(|v| {
                if v.is_finite() {
                    ((v - lo) / span * 255.0).clamp(0.0, 255.0).round() as u8
                } else {
                    0
                }
            })
            .collect();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use e3pose_core::nalgebra::{Matrix3, Matrix4, Rotation3};
    use ndarray::Array3;

    fn ball(grid: &Grid, centre: Point3<f64>, radius: f64) -> Volume {
        let d = grid.dims();
        let data = Array3::from_shape_fn((d[0], d[1], d[2]), |(i, j, k)| {
            let w = grid.voxel_to_world(Point3::new(i as f64, j as f64, k as f64));
            if (w - centre).norm() < radius {
                1.0
            } else {
                0.1
            }
        });
        Volume::new(data, *grid.affine()).expect("volume")
    }

    fn check(s: &Snapshot) {
        assert_eq!(s.views.len(), 3);
        for v in &s.views {
            assert!(v.width >= 1 && v.width <= MAX_VIEW_PIXELS, "{}", v.width);
            assert_eq!(v.gray.len(), v.width * v.height);
            assert_eq!(v.outline.len(), v.width * v.height);
            assert!(v.pixel_mm.is_finite() && v.pixel_mm > 0.0);
        }
    }

    #[test]
    fn a_ball_shows_in_every_view_with_its_outline_and_axes() {
        let centre = Point3::new(10.0, -20.0, 30.0);
        let grid =
            Grid::centred([40, 40, 30], &Matrix3::identity(), [4.0; 3], centre).expect("grid");
        let vol = ball(&grid, centre, 30.0);
        let mask = Mask::threshold(vol.data(), 0.5);
        let pose = Pose::new(Rotation3::identity(), centre.coords);
        let s = build(
            &vol,
            Some(MaskOnGrid {
                mask: &mask,
                grid: &grid,
            }),
            Some(&pose),
        );
        check(&s);
        assert_eq!(s.centred_on, "brain centre");
        for v in &s.views {
            let centre_px = v.width / 2 * v.width + v.width / 2;
            assert_eq!(v.gray[centre_px], 255, "{}: the ball is bright", v.name);
            assert_eq!(v.outline[centre_px], 0, "{}: inside is not outline", v.name);
            let ring = v.outline.iter().filter(|&&o| o == 1).count();
            assert!(ring > 20, "{}: outline of {ring} pixels", v.name);
            let head = v.head_px.expect("pose given");
            assert!((head[0] - v.width as f64 / 2.0).abs() < 1.0, "{:?}", head);
        }
        // Axial (right = L, down = P): e_x (L) points right, e_y (P) down, e_z (S) is out of plane.
        let axial = &s.views[0];
        let [ex, ey, ez] = axial.axes_px.expect("pose given");
        let len = AXIS_LENGTH_MM / axial.pixel_mm;
        assert!((ex[0] - len).abs() < 1e-9 && ex[1].abs() < 1e-9);
        assert!((ey[1] - len).abs() < 1e-9 && ey[0].abs() < 1e-9);
        assert!(ez[0].abs() < 1e-9 && ez[1].abs() < 1e-9);
        // Coronal (down = I): e_z (S) points up.
        let [_, _, ez] = s.views[1].axes_px.expect("pose given");
        assert!(ez[1] < 0.0);
    }

    #[test]
    fn odd_grids_do_not_panic() {
        let oblique = Rotation3::from_euler_angles(0.4, -0.7, 1.1);
        let mut affine = Matrix4::identity();
        affine
            .fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&(oblique.matrix() * Matrix3::from_diagonal(&Vector3::new(2.0, 3.5, 7.0))));
        affine[(0, 3)] = -100.0;
        let grids = [
            Grid::centred([1, 1, 1], &Matrix3::identity(), [5.0; 3], Point3::origin()),
            Grid::centred(
                [2, 1, 3],
                &Matrix3::identity(),
                [1.0, 9.0, 0.5],
                Point3::origin(),
            ),
            Grid::centred(
                [300, 4, 2],
                &Matrix3::identity(),
                [1.0, 6.0, 6.0],
                Point3::origin(),
            ),
            Grid::new([17, 9, 5], affine),
        ];
        for grid in grids {
            let grid = grid.expect("grid");
            let vol = ball(&grid, grid.centre(), 10.0);
            let mask = Mask::threshold(vol.data(), 0.5);
            let far = Pose::new(oblique, Vector3::new(1e4, -1e4, 1e4));
            let on = Some(MaskOnGrid {
                mask: &mask,
                grid: &grid,
            });
            check(&build(&vol, None, None));
            check(&build(&vol, on, Some(&far)));
            let nan = Pose::new(oblique, Vector3::repeat(f64::NAN));
            let s = build(&vol, on, Some(&nan));
            check(&s);
            assert_eq!(s.centred_on, "FOV centre");
            assert!(
                s.views
                    .iter()
                    .all(|v| v.head_px.is_none() && v.axes_px.is_none())
            );
        }
    }
}
