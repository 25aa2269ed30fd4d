//! PNG montages: orthogonal slices through the head, with a label overlay.
//!
//! Rows of [`montage`]:
//! 1. the phantom sampled finely in the fetal head frame: a parasagittal
//!    plane 4 mm right of the midline (the midline itself is the CSF of the
//!    interhemispheric fissure), coronal and axial planes through the head
//!    origin, and an axial plane through the eyes;
//! 2. the same with the brain (red) and eye (green) labels overlaid;
//! 3. the phantom sampled finely on the navigator's own orthogonal planes
//!    through the voxel nearest the head origin (the whole field of view);
//! 4. the navigator itself on those planes (nearest-voxel display), overlaid.
//!
//! Display follows the radiological convention: world planes show the
//! patient's right on the left and anterior/superior at the top; head-frame
//! planes do the same for the fetus (sagittal: anterior on the left).

use std::path::Path;

use e3pose_core::{Pose, Volume};
use nalgebra::{Point3, Vector3};
use ndarray::Array3;
use rayon::prelude::*;

use crate::SimError;
use crate::acquisition::Acquisition;
use crate::phantom::Phantom;

/// Offset of the montage's sagittal plane from the midline (mm).
pub const SAGITTAL_OFFSET_MM: f64 = 4.0;

/// An 8-bit RGB image.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl RgbImage {
    pub fn new(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            data: vec![0; width * height * 3],
        }
    }

    pub(crate) fn put(&mut self, x: usize, y: usize, c: [u8; 3]) {
        if x < self.width && y < self.height {
            let i = (y * self.width + x) * 3;
            self.data[i..i + 3].copy_from_slice(&c);
        }
    }

    fn blit(&mut self, tile: &RgbImage, x0: usize, y0: usize) {
        for y in 0..tile.height {
            for x in 0..tile.width {
                let i = (y * tile.width + x) * 3;
                self.put(
                    x0 + x,
                    y0 + y,
                    [tile.data[i], tile.data[i + 1], tile.data[i + 2]],
                );
            }
        }
    }

    pub fn write_png(&self, path: &Path) -> Result<(), SimError> {
        let file = std::fs::File::create(path).map_err(|e| SimError::io(path, e))?;
        let mut enc = png::Encoder::new(
            std::io::BufWriter::new(file),
            self.width as u32,
            self.height as u32,
        );
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc
            .write_header()
            .map_err(|e| SimError::Png(e.to_string()))?;
        w.write_image_data(&self.data)
            .map_err(|e| SimError::Png(e.to_string()))?;
        w.finish().map_err(|e| SimError::Png(e.to_string()))
    }
}

/// A sampled 2-D slice: values and labels, row-major, `w` × `h`.
#[derive(Debug, Clone)]
struct Slice {
    w: usize,
    h: usize,
    values: Vec<f32>,
    labels: Vec<u8>,
}

/// A display plane: pixel (x, y) is at `centre + (x − w/2)·pixel·right + (y − h/2)·pixel·down`.
#[derive(Debug, Clone, Copy)]
struct View {
    centre: Point3<f64>,
    right: Vector3<f64>,
    down: Vector3<f64>,
    w: usize,
    h: usize,
    pixel: f64,
}

fn view(
    centre: Point3<f64>,
    right: Vector3<f64>,
    down: Vector3<f64>,
    w: usize,
    h: usize,
    pixel: f64,
) -> View {
    View {
        centre,
        right,
        down,
        w,
        h,
        pixel,
    }
}

/// Samples the phantom (noise-free, point samples) on a view.
fn sample_plane(phantom: &Phantom, pose: &Pose, v: View) -> Slice {
    let View {
        centre,
        right,
        down,
        w,
        h,
        pixel,
    } = v;
    let inv = pose.inverse();
    let rows: Vec<(Vec<f32>, Vec<u8>)> = (0..h)
        .into_par_iter()
        .map(|y| {
            let mut v = Vec::with_capacity(w);
            let mut l = Vec::with_capacity(w);
            for x in 0..w {
                let p = centre
                    + right * ((x as f64 + 0.5 - w as f64 / 2.0) * pixel)
                    + down * ((y as f64 + 0.5 - h as f64 / 2.0) * pixel);
                let c = phantom.classify(&p, &inv);
                v.push(phantom.signal(c.tissue, &p, &inv) as f32);
                l.push(c.tissue.label());
            }
            (v, l)
        })
        .collect();
    let mut s = Slice {
        w,
        h,
        values: Vec::with_capacity(w * h),
        labels: Vec::with_capacity(w * h),
    };
    for (v, l) in rows {
        s.values.extend(v);
        s.labels.extend(l);
    }
    s
}

/// Display window [0, high] with high at the 99.5th percentile of the non-zero values.
fn window(slices: &[&Slice]) -> f32 {
    let mut v: Vec<f32> = slices
        .iter()
        .flat_map(|s| s.values.iter().copied())
        .filter(|&x| x > 0.0)
        .collect();
    if v.is_empty() {
        return 1.0;
    }
    let k = ((v.len() as f64 * 0.995) as usize).min(v.len() - 1);
    let (_, hi, _) = v.select_nth_unstable_by(k, |a, b| a.total_cmp(b));
    hi.max(1e-6)
}

const BRAIN: [f32; 3] = [255.0, 50.0, 40.0];
/// The montage's background and caption text (DejaVu Sans, through plotters).
const BACKGROUND: [u8; 3] = [24, 24, 32];
const CAPTION_INK: [u8; 3] = [235, 235, 215];
const CAPTION_PX: f64 = 20.0;
const EYES: [f32; 3] = [40.0, 255.0, 60.0];

fn to_rgb(s: &Slice, hi: f32, overlay: bool) -> RgbImage {
    let mut img = RgbImage::new(s.w, s.h);
    for y in 0..s.h {
        for x in 0..s.w {
            let i = y * s.w + x;
            let g = (s.values[i] / hi * 255.0).clamp(0.0, 255.0);
            let mut c = [g, g, g];
            let l = s.labels[i];
            if overlay && l > 0 {
                let col = if l == 1 { BRAIN } else { EYES };
                let edge = [(1i64, 0i64), (-1, 0), (0, 1), (0, -1)]
                    .iter()
                    .any(|(dx, dy)| {
                        let (xx, yy) = (x as i64 + dx, y as i64 + dy);
                        xx < 0
                            || yy < 0
                            || xx >= s.w as i64
                            || yy >= s.h as i64
                            || s.labels[yy as usize * s.w + xx as usize] != l
                    });
                let a = if edge { 0.9 } else { 0.28 };
                for ch in 0..3 {
                    c[ch] = c[ch] * (1.0 - a) + col[ch] * a;
                }
            }
            img.put(x, y, [c[0] as u8, c[1] as u8, c[2] as u8]);
        }
    }
    img
}

/// A slice of a voxel volume (nearest voxel) on the plane through voxel
/// `index` along `normal_axis`, displayed with `right`/`down` voxel axes
/// (negative = flipped), upscaled by `zoom`.
fn volume_slice(
    vol: &Volume,
    labels: &Array3<u8>,
    normal_axis: usize,
    index: usize,
    right: (usize, bool),
    down: (usize, bool),
    zoom: usize,
) -> Slice {
    let d = vol.dims();
    let (w, h) = (d[right.0] * zoom, d[down.0] * zoom);
    let mut s = Slice {
        w,
        h,
        values: vec![0.0; w * h],
        labels: vec![0; w * h],
    };
    for y in 0..h {
        for x in 0..w {
            let mut ijk = [0usize; 3];
            ijk[normal_axis] = index;
            let (a, b) = (x / zoom, y / zoom);
            ijk[right.0] = if right.1 { d[right.0] - 1 - a } else { a };
            ijk[down.0] = if down.1 { d[down.0] - 1 - b } else { b };
            s.values[y * w + x] = vol.data()[ijk];
            s.labels[y * w + x] = labels[ijk];
        }
    }
    s
}

/// Options of [`montage`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MontageOptions {
    /// Pixel size of the phantom rows on the navigator planes (mm).
    pub fine_mm: f64,
    /// Pixel size of the head-frame rows (mm).
    pub head_pixel_mm: f64,
    /// Field of view of the head-frame rows (mm).
    pub head_fov_mm: f64,
}

impl Default for MontageOptions {
    fn default() -> Self {
        Self {
            fine_mm: 1.0,
            head_pixel_mm: 0.5,
            head_fov_mm: 180.0,
        }
    }
}

/// The montage described in the module docs, for a navigator `nav` of `phantom`.
pub fn montage(
    phantom: &Phantom,
    nav: &Acquisition,
    options: &MontageOptions,
) -> Result<RgbImage, SimError> {
    crate::check_range("montage pixel (mm)", options.fine_mm, 0.1, 10.0)?;
    crate::check_range("montage pixel (mm)", options.head_pixel_mm, 0.1, 10.0)?;
    crate::check_range("montage FOV (mm)", options.head_fov_mm, 10.0, 1000.0)?;
    let pose = nav.pose;
    let r = pose.rotation.matrix();
    let (ex, ey, ez): (Vector3<f64>, Vector3<f64>, Vector3<f64>) =
        (r.column(0).into(), r.column(1).into(), r.column(2).into());
    let origin = Point3::from(pose.translation);
    let [le, re] = phantom.eye_centres();
    let eye_level = origin + ez * (0.5 * (le.z + re.z));
    let hp = options.head_pixel_mm;
    let n = (options.head_fov_mm / hp).round() as usize;
    // Head frame: sagittal (anterior left, superior up), coronal and axial (fetal right on the left).
    let head = [
        sample_plane(
            phantom,
            &pose,
            view(origin + ex * SAGITTAL_OFFSET_MM, -ey, -ez, n, n, hp),
        ),
        sample_plane(phantom, &pose, view(origin, -ex, -ez, n, n, hp)),
        sample_plane(phantom, &pose, view(origin, -ex, -ey, n, n, hp)),
        sample_plane(phantom, &pose, view(eye_level, -ex, -ey, n, n, hp)),
    ];
    let f = options.fine_mm;
    // Navigator planes through the voxel nearest the head origin.
    let grid = nav.volume.grid();
    let v = grid.world_to_voxel(origin);
    let d = grid.dims();
    let idx: [usize; 3] = std::array::from_fn(|a| (v[a].round().max(0.0) as usize).min(d[a] - 1));
    let dirs = grid.direction();
    let sp = grid.spacing();
    let col = |a: usize| -> Vector3<f64> { dirs.column(a).into() };
    // plane centre: the world point of voxel idx projected into the FOV centre along the in-plane axes
    let c = grid.centre();
    let plane_centre = |normal: usize| {
        let mut p = c;
        let off = grid.voxel_to_world(Point3::new(idx[0] as f64, idx[1] as f64, idx[2] as f64)) - c;
        p += col(normal) * off.dot(&col(normal));
        p
    };
    let e = grid.extent();
    let px = |mm: f64| ((mm / f).round() as usize).max(1);
    let fine = [
        // axial-like (normal k): right = +i, down = +j
        sample_plane(
            phantom,
            &pose,
            view(plane_centre(2), col(0), col(1), px(e[0]), px(e[1]), f),
        ),
        // coronal-like (normal j): right = +i, down = −k
        sample_plane(
            phantom,
            &pose,
            view(plane_centre(1), col(0), -col(2), px(e[0]), px(e[2]), f),
        ),
        // sagittal-like (normal i): right = +j, down = −k
        sample_plane(
            phantom,
            &pose,
            view(plane_centre(0), col(1), -col(2), px(e[1]), px(e[2]), f),
        ),
    ];
    let zoom = ((sp[0] / f).round() as usize).max(1);
    let coarse = [
        volume_slice(
            &nav.volume,
            &nav.labels,
            2,
            idx[2],
            (0, false),
            (1, false),
            zoom,
        ),
        volume_slice(
            &nav.volume,
            &nav.labels,
            1,
            idx[1],
            (0, false),
            (2, true),
            zoom,
        ),
        volume_slice(
            &nav.volume,
            &nav.labels,
            0,
            idx[0],
            (1, false),
            (2, true),
            zoom,
        ),
    ];
    let hw = window(&head.iter().collect::<Vec<_>>());
    let fw = window(&fine.iter().collect::<Vec<_>>());
    let cw = window(&coarse.iter().collect::<Vec<_>>());
    let ga = phantom.biometry.ga_weeks;
    let captions = [
        format!(
            "Phantom at {hp} mm in the fetal head frame: sagittal (4 mm off the midline), coronal, axial, axial through the eyes. GA {ga:.1} weeks"
        ),
        "The same with the labels: brain (red), eyes (green)".to_string(),
        format!(
            "Phantom at {f} mm on the navigator's planes through the head (ij, ik, jk), whole field of view"
        ),
        format!(
            "Navigator at {:.0} mm (noise SNR {:.0}, bias field, spin history), with labels",
            sp[0],
            if nav.noise_sigma > 0.0 {
                nav.reference_signal / nav.noise_sigma
            } else {
                f64::INFINITY
            }
        ),
    ];
    let rows: Vec<Vec<RgbImage>> = vec![
        head.iter().map(|s| to_rgb(s, hw, false)).collect(),
        head.iter().map(|s| to_rgb(s, hw, true)).collect(),
        fine.iter().map(|s| to_rgb(s, fw, false)).collect(),
        coarse.iter().map(|s| to_rgb(s, cw, true)).collect(),
    ];
    let gap = 6;
    let caption_h = 34;
    let mut caption_w = 0;
    for c in &captions {
        caption_w = caption_w.max(crate::chart::text_width(c, CAPTION_PX)? + 2 * gap);
    }
    let width = rows
        .iter()
        .map(|r| r.iter().map(|t| t.width + gap).sum::<usize>())
        .max()
        .unwrap_or(0)
        .max(caption_w)
        + gap;
    let height = rows
        .iter()
        .map(|r| r.iter().map(|t| t.height).max().unwrap_or(0) + gap + caption_h)
        .sum::<usize>()
        + gap;
    let mut out = RgbImage::new(width, height);
    for px in out.data.chunks_mut(3) {
        px.copy_from_slice(&BACKGROUND);
    }
    let mut y = gap;
    let mut caption_at = Vec::with_capacity(captions.len());
    for (r, caption) in rows.iter().zip(&captions) {
        caption_at.push((caption.as_str(), (gap + 2) as i32, (y + 6) as i32));
        y += caption_h;
        let mut x = gap;
        let rh = r.iter().map(|t| t.height).max().unwrap_or(0);
        for t in r {
            out.blit(t, x, y + (rh - t.height) / 2);
            x += t.width + gap;
        }
        y += rh + gap;
    }
    crate::chart::draw_on(&mut out, |area| {
        let style = crate::chart::text_style(CAPTION_PX, CAPTION_INK);
        for &(text, x, y) in &caption_at {
            area.draw_text(text, &style, (x, y))?;
        }
        Ok(())
    })?;
    Ok(out)
}

/// A false-colour tissue map of the head-frame planes (sagittal at `sagittal_offset_mm`
/// from the midline, coronal, axial through the head origin), for checking anatomy.
pub fn tissue_map(
    phantom: &Phantom,
    pose: &Pose,
    fov_mm: f64,
    pixel_mm: f64,
    sagittal_offset_mm: f64,
) -> Result<RgbImage, SimError> {
    crate::check_range("tissue map pixel (mm)", pixel_mm, 0.1, 10.0)?;
    crate::check_range("tissue map FOV (mm)", fov_mm, 10.0, 1000.0)?;
    let r = pose.rotation.matrix();
    let (ex, ey, ez): (Vector3<f64>, Vector3<f64>, Vector3<f64>) =
        (r.column(0).into(), r.column(1).into(), r.column(2).into());
    let o = Point3::from(pose.translation);
    let n = (fov_mm / pixel_mm).round() as usize;
    let inv = pose.inverse();
    let planes = [
        (o + ex * sagittal_offset_mm, -ey, -ez),
        (o, -ex, -ez),
        (o, -ex, -ey),
    ];
    let gap = 4;
    let mut out = RgbImage::new(3 * (n + gap) + gap, n + 2 * gap);
    for (pi, (c, right, down)) in planes.iter().enumerate() {
        for y in 0..n {
            for x in 0..n {
                let p = c
                    + right * ((x as f64 + 0.5 - n as f64 / 2.0) * pixel_mm)
                    + down * ((y as f64 + 0.5 - n as f64 / 2.0) * pixel_mm);
                let t = phantom.classify(&p, &inv).tissue as usize;
                let h = (t as u32).wrapping_mul(2654435761);
                let col = [
                    (h >> 24) as u8 | 0x30,
                    (h >> 16) as u8 | 0x30,
                    (h >> 8) as u8 | 0x30,
                ];
                out.put(
                    gap + pi * (n + gap) + x,
                    gap + y,
                    if t == 0 { [0, 0, 0] } else { col },
                );
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{ArtifactSpec, NavigatorSpec, acquire_navigator};

    #[test]
    fn montage_captions_are_drawn_in_the_embedded_font() {
        let phantom = Phantom::sample(30.0, 1).expect("phantom");
        let pose = phantom.rest_pose();
        let spec = NavigatorSpec::new(Point3::from(pose.translation));
        let nav =
            acquire_navigator(&phantom, &pose, &spec, &ArtifactSpec::none(), 1).expect("navigator");
        let options = MontageOptions {
            fine_mm: 3.0,
            head_pixel_mm: 2.0,
            head_fov_mm: 60.0,
        };
        let img = montage(&phantom, &nav, &options).expect("montage");
        // the small tiles leave the longest caption to set the width
        let widest = crate::chart::text_width(
            "The same with the labels: brain (red), eyes (green)",
            CAPTION_PX,
        )
        .expect("font");
        assert!(img.width > widest, "{} <= {widest}", img.width);
        // the first caption's band: glyphs in full ink and antialiased edges
        let band = &img.data[6 * img.width * 3..36 * img.width * 3];
        let ink = band.chunks_exact(3).filter(|p| *p == CAPTION_INK).count();
        let edges = band
            .chunks_exact(3)
            .filter(|p| *p != CAPTION_INK && *p != BACKGROUND)
            .count();
        assert!(ink > 100 && edges > 100, "{ink} full, {edges} edge pixels");
    }
}
