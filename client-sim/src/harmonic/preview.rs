//! A PNG montage of one harmonic phantom and one of its navigators.
//!
//! Row 1: the phantom (noise-free, 0.5 mm point samples) on head-frame
//! planes: sagittal 4 mm right of the midline (anterior on the left,
//! superior up), sagittal through the right eye, coronal through the head
//! origin and axial through the eyes (fetal right on the left, anterior up).
//! Row 2: the same with brain (red) and eye (green) labels. Row 3: the
//! navigator's three voxel planes through the head origin
//! ([`crate::slices::volume_panels`]), with e_y (yellow) and e_z (cyan).

use e3pose_core::Pose;
use nalgebra::{Point3, Vector3};
use rayon::prelude::*;

use super::HarmonicPhantom;
use crate::SimError;
use crate::acquisition::Acquisition;
use crate::preview::RgbImage;
use crate::slices::{shade, volume_panels, white_level};

struct Plane {
    centre: Point3<f64>,
    right: Vector3<f64>,
    down: Vector3<f64>,
}

fn sample(
    p: &HarmonicPhantom,
    pose: &Pose,
    plane: &Plane,
    n: usize,
    px: f64,
) -> (Vec<f32>, Vec<u8>) {
    let inv = pose.inverse();
    let rows: Vec<(Vec<f32>, Vec<u8>)> = (0..n)
        .into_par_iter()
        .map(|y| {
            let mut v = Vec::with_capacity(n);
            let mut l = Vec::with_capacity(n);
            for x in 0..n {
                let w = plane.centre
                    + plane.right * ((x as f64 + 0.5 - n as f64 / 2.0) * px)
                    + plane.down * ((y as f64 + 0.5 - n as f64 / 2.0) * px);
                let (t, _) = p.classify(&w, &inv);
                v.push(p.signal(t, &w, &inv) as f32);
                l.push(t.label());
            }
            (v, l)
        })
        .collect();
    let mut vals = Vec::with_capacity(n * n);
    let mut labs = Vec::with_capacity(n * n);
    for (v, l) in rows {
        vals.extend(v);
        labs.extend(l);
    }
    (vals, labs)
}

fn blit(dst: &mut RgbImage, src: &RgbImage, x0: usize, y0: usize) {
    for y in 0..src.height {
        for x in 0..src.width {
            let i = (y * src.width + x) * 3;
            dst.put(
                x0 + x,
                y0 + y,
                [src.data[i], src.data[i + 1], src.data[i + 2]],
            );
        }
    }
}

/// The montage described in the module docs (head-frame FOV 180 mm).
pub fn montage(p: &HarmonicPhantom, nav: &Acquisition) -> Result<RgbImage, SimError> {
    let pose = nav.pose;
    let r = pose.rotation.matrix();
    let (ex, ey, ez): (Vector3<f64>, Vector3<f64>, Vector3<f64>) =
        (r.column(0).into(), r.column(1).into(), r.column(2).into());
    let o = Point3::from(pose.translation);
    let [le, re] = p.eye_centres();
    let eye_z = 0.5 * (le.z + re.z);
    let planes = [
        Plane {
            centre: o + ex * 4.0,
            right: -ey,
            down: -ez,
        },
        Plane {
            centre: o + ex * re.x,
            right: -ey,
            down: -ez,
        },
        Plane {
            centre: o,
            right: -ex,
            down: -ez,
        },
        Plane {
            centre: o + ez * eye_z,
            right: -ex,
            down: -ey,
        },
    ];
    let (n, px) = (360usize, 0.5);
    let sampled: Vec<(Vec<f32>, Vec<u8>)> = planes
        .iter()
        .map(|pl| sample(p, &pose, pl, n, px))
        .collect();
    let hi = white_level(sampled.iter().flat_map(|(v, _)| v.iter()));
    let gap = 6;
    let nav_panel = {
        let v = nav.volume.grid().world_to_voxel(o);
        let m = crate::dataset::volume_to_canonical(&pose, nav.volume.grid());
        let d = nav.volume.dims();
        let zoom = (4 * n / d.iter().copied().max().unwrap_or(1) / 3).max(1);
        volume_panels(&nav.volume, &nav.labels, &v, Some(m.matrix()), zoom)?
    };
    let width = (4 * n + 3 * gap).max(nav_panel.width);
    let mut img = RgbImage::new(width, 2 * n + nav_panel.height + 2 * gap);
    for (k, (vals, labs)) in sampled.iter().enumerate() {
        for overlay in [false, true] {
            let mut tile = RgbImage::new(n, n);
            for y in 0..n {
                for x in 0..n {
                    let i = y * n + x;
                    let l = if overlay { labs[i] } else { 0 };
                    let edge = l > 0
                        && [(1i64, 0i64), (-1, 0), (0, 1), (0, -1)]
                            .iter()
                            .any(|(dx, dy)| {
                                let (xx, yy) = (x as i64 + dx, y as i64 + dy);
                                xx < 0
                                    || yy < 0
                                    || xx >= n as i64
                                    || yy >= n as i64
                                    || labs[yy as usize * n + xx as usize] != l
                            });
                    let g = (vals[i] / hi * 255.0).clamp(0.0, 255.0);
                    tile.put(x, y, shade(g, l, edge));
                }
            }
            let y0 = if overlay { n + gap } else { 0 };
            blit(&mut img, &tile, k * (n + gap), y0);
        }
    }
    blit(&mut img, &nav_panel, 0, 2 * (n + gap));
    Ok(img)
}
