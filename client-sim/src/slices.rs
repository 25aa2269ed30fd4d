//! Centre slices of a voxel volume with its label map, for looking at
//! exported datasets (any phantom family, or real data in the same layout).
//!
//! [`volume_panels`] draws the three planes through a voxel along the
//! stored array's axes: for the plane normal to axis a, the lower remaining
//! axis runs to the right and the higher one upwards. Brain voxels are tinted
//! red, eyes green (label outlines drawn solid); optionally the head axes
//! e_y (yellow, posterior→anterior) and e_z (cyan, inferior→superior) are
//! drawn from the centre as their in-plane projections.
//! [`dataset_frame_panels`] adds a second row through the eyes' centroid.

use std::path::Path;

use e3pose_core::{Volume, nifti};
use nalgebra::{Matrix3, Point3};
use ndarray::Array3;

use crate::SimError;
use crate::preview::RgbImage;

const BRAIN: [f32; 3] = [255.0, 50.0, 40.0];
const EYES: [f32; 3] = [40.0, 255.0, 60.0];
const E_Y: [u8; 3] = [255, 230, 0];
const E_Z: [u8; 3] = [0, 220, 255];

/// The 99.5th percentile of the positive values (display white level).
pub(crate) fn white_level<'a>(values: impl Iterator<Item = &'a f32>) -> f32 {
    let mut v: Vec<f32> = values.copied().filter(|&x| x > 0.0).collect();
    if v.is_empty() {
        return 1.0;
    }
    let k = ((v.len() as f64 * 0.995) as usize).min(v.len() - 1);
    let (_, hi, _) = v.select_nth_unstable_by(k, |a, b| a.total_cmp(b));
    hi.max(1e-6)
}

/// Grey value with a label tint (outline where a neighbour differs).
pub(crate) fn shade(g: f32, label: u8, edge: bool) -> [u8; 3] {
    let mut c = [g; 3];
    if label > 0 {
        let col = if label == 1 { BRAIN } else { EYES };
        let a = if edge { 0.9 } else { 0.3 };
        for ch in 0..3 {
            c[ch] = c[ch] * (1.0 - a) + col[ch] * a;
        }
    }
    [c[0] as u8, c[1] as u8, c[2] as u8]
}

pub(crate) fn draw_line(img: &mut RgbImage, a: (f64, f64), b: (f64, f64), col: [u8; 3]) {
    let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
    for s in 0..=n {
        let t = s as f64 / n as f64;
        let (x, y) = (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t);
        for (dx, dy) in [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0)] {
            let (px, py) = (x + dx, y + dy);
            if px >= 0.0 && py >= 0.0 {
                img.put(px as usize, py as usize, col);
            }
        }
    }
}

/// Three orthogonal planes through voxel `centre` (fractional indices are
/// rounded), side by side, each voxel drawn as `zoom`×`zoom` pixels.
/// `axes`: columns e_x, e_y, e_z of the head frame along the voxel axes.
pub fn volume_panels(
    volume: &Volume,
    labels: &Array3<u8>,
    centre: &Point3<f64>,
    axes: Option<&Matrix3<f64>>,
    zoom: usize,
) -> Result<RgbImage, SimError> {
    let d = volume.dims();
    let ld = labels.dim();
    if [ld.0, ld.1, ld.2] != d {
        return Err(SimError::param("labels", "shape differs from the volume's"));
    }
    let zoom = zoom.clamp(1, 32);
    let hi = white_level(volume.data().iter());
    let idx: [usize; 3] =
        std::array::from_fn(|a| (centre[a].round().max(0.0) as usize).min(d[a] - 1));
    let planes = [(0usize, 1usize, 2usize), (1, 0, 2), (2, 0, 1)];
    let gap = 4 * zoom.max(2);
    let width: usize = planes.iter().map(|p| d[p.1] * zoom).sum::<usize>() + gap * 2;
    let height = planes.iter().map(|p| d[p.2] * zoom).max().unwrap_or(1);
    let mut img = RgbImage::new(width, height);
    let mut x0 = 0;
    for &(n, u, v) in &planes {
        let (w, h) = (d[u] * zoom, d[v] * zoom);
        let at = |a: usize, b: usize| {
            let mut ijk = [0usize; 3];
            ijk[n] = idx[n];
            ijk[u] = a;
            ijk[v] = b;
            ijk
        };
        for y in 0..h {
            let b = d[v] - 1 - y / zoom;
            for x in 0..w {
                let a = x / zoom;
                let ijk = at(a, b);
                let l = labels[ijk];
                let edge = l > 0
                    && [(1i64, 0i64), (-1, 0), (0, 1), (0, -1)]
                        .iter()
                        .any(|(da, db)| {
                            let (aa, bb) = (a as i64 + da, b as i64 + db);
                            aa < 0
                                || bb < 0
                                || aa >= d[u] as i64
                                || bb >= d[v] as i64
                                || labels[at(aa as usize, bb as usize)] != l
                        });
                let g = (volume.data()[ijk] / hi * 255.0).clamp(0.0, 255.0);
                img.put(x0 + x, y, shade(g, l, edge));
            }
        }
        if let Some(m) = axes {
            let z = zoom as f64;
            let c = (
                x0 as f64 + (centre[u] + 0.5) * z,
                (d[v] as f64 - 0.5 - centre[v]) * z,
            );
            let len = 0.12 * d.iter().copied().max().unwrap_or(1) as f64 * z;
            for (col, colour) in [(1usize, E_Y), (2, E_Z)] {
                let e = m.column(col);
                let tip = (c.0 + e[u] * len, c.1 - e[v] * len);
                draw_line(&mut img, c, tip, colour);
            }
        }
        x0 += w + gap;
    }
    Ok(img)
}

/// [`volume_panels`] of frame `frame_id` of a dataset directory (the layout
/// of [`crate::dataset`]), centred on the pose's head origin, with its axes.
pub fn dataset_frame_panels(dir: &Path, frame_id: &str, zoom: usize) -> Result<RgbImage, SimError> {
    let csv_path = dir.join("poses.csv");
    let text = std::fs::read_to_string(&csv_path).map_err(|e| SimError::io(&csv_path, e))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let col = |name: &str| header.iter().position(|c| *c == name);
    let (Some(fid), Some(rx), Some(ti)) = (col("frame_id"), col("rot_x"), col("t_vox_i")) else {
        return Err(SimError::Csv {
            path: csv_path.display().to_string(),
            line: 1,
            reason: "needs frame_id, rot_x..rot_z and t_vox_i..t_vox_k".into(),
        });
    };
    let (line_no, row) = lines
        .enumerate()
        .map(|(k, l)| (k + 2, l.split(',').collect::<Vec<_>>()))
        .find(|(_, r)| r.get(fid) == Some(&frame_id))
        .ok_or_else(|| SimError::param("frame", format!("{frame_id} is not in poses.csv")))?;
    let num = |k: usize| -> Result<f64, SimError> {
        row.get(k)
            .and_then(|s| s.parse::<f64>().ok())
            .ok_or_else(|| SimError::Csv {
                path: csv_path.display().to_string(),
                line: line_no,
                reason: format!("column {} is not a number", k + 1),
            })
    };
    let m = crate::dataset::rotation_from_euler_xyz_deg([num(rx)?, num(rx + 1)?, num(rx + 2)?]);
    let centre = Point3::new(num(ti)?, num(ti + 1)?, num(ti + 2)?);
    let image = nifti::read_volume(dir.join("images").join(format!("{frame_id}.nii.gz")))?;
    let lab = nifti::read_volume(dir.join("labels").join(format!("{frame_id}.nii.gz")))?;
    let labels = lab.data().mapv(|v| v.round().clamp(0.0, 255.0) as u8);
    let top = volume_panels(&image, &labels, &centre, Some(m.matrix()), zoom)?;
    // a second row through the eyes' centroid, when the labels have eyes
    let eyes = e3pose_core::Mask::from_labels(&labels, 2).centre_of_mass();
    let Some(eyes) = eyes else {
        return Ok(top);
    };
    let bottom = volume_panels(&image, &labels, &eyes, Some(m.matrix()), zoom)?;
    let gap = 2 * zoom.max(2);
    let mut img = RgbImage::new(
        top.width.max(bottom.width),
        top.height + gap + bottom.height,
    );
    for (tile, y0) in [(&top, 0), (&bottom, top.height + gap)] {
        for y in 0..tile.height {
            for x in 0..tile.width {
                let i = (y * tile.width + x) * 3;
                img.put(
                    x,
                    y0 + y,
                    [tile.data[i], tile.data[i + 1], tile.data[i + 2]],
                );
            }
        }
    }
    Ok(img)
}
