//! Pictures to check a distance field by eye: an axial and a sagittal slice with the CT
//! in grey on the left, the signed distance as a colour map on the right, and the
//! air/tissue boundary drawn on both (in the spirit of the source method's
//! distance-field figure).

use std::path::Path;

use ct_volume::{CtScan, Volume};

/// Which slice to draw.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Plane {
    /// Constant z: drawn anterior at the top, the patient's right on the right.
    Axial,
    /// Constant x: drawn superior at the top, anterior to the right.
    Sagittal,
}

/// Writes the two-panel picture of `plane` through voxel index `index` to `path`.
/// Distances are in metres; the colour map spans 0..`range_m` in air.
pub fn write_slice_png(
    path: &Path,
    scan: &CtScan,
    sdf: &Volume<f32>,
    plane: Plane,
    index: usize,
    range_m: f32,
) -> std::io::Result<()> {
    let [nx, ny, nz] = scan.dims;
    // (width, height, voxel at pixel (u, v)), v = 0 at the top of the picture.
    let (w, h): (usize, usize) = match plane {
        Plane::Axial => (nx, ny),
        Plane::Sagittal => (ny, nz),
    };
    let voxel = |u: usize, v: usize| -> usize {
        match plane {
            Plane::Axial => scan.index(u, ny - 1 - v, index.min(nz - 1)),
            Plane::Sagittal => scan.index(index.min(nx - 1), u, nz - 1 - v),
        }
    };
    // Upscale small volumes so the picture is at least ~400 pixels high, and correct
    // for anisotropic spacing.
    let s = scan.affine.spacing();
    let (su, sv) = match plane {
        Plane::Axial => (s[0], s[1]),
        Plane::Sagittal => (s[1], s[2]),
    };
    let pixel_m = (su.min(sv)).min(h as f64 * sv / 400.0);
    let (width, height) = ((w as f64 * su / pixel_m).round() as usize, (h as f64 * sv / pixel_m).round() as usize);
    let mut rgb = vec![0u8; 2 * width * height * 3];
    for py in 0..height {
        for px in 0..width {
            let u = ((px as f64 + 0.5) * pixel_m / su) as usize;
            let v = ((py as f64 + 0.5) * pixel_m / sv) as usize;
            let (u, v) = (u.min(w - 1), v.min(h - 1));
            let i = voxel(u, v);
            let d = sdf.data[i];
            let boundary = [(1, 0), (0, 1)].iter().any(|&(du, dv)| {
                let (u2, v2) = (u + du, v + dv);
                u2 < w && v2 < h && (sdf.data[voxel(u2, v2)] > 0.0) != (d > 0.0)
            });
            let grey = ((scan.data[i] + 1000.0) / 2000.0 * 255.0).clamp(0.0, 255.0) as u8;
            let left = if boundary { [255, 60, 60] } else { [grey; 3] };
            let right = if boundary {
                [255, 255, 255]
            } else if d > 0.0 {
                colour_map((d / range_m).clamp(0.0, 1.0))
            } else {
                [grey / 3, grey / 3, grey / 3]
            };
            let row = py * 2 * width;
            rgb[(row + px) * 3..(row + px) * 3 + 3].copy_from_slice(&left);
            rgb[(row + width + px) * 3..(row + width + px) * 3 + 3].copy_from_slice(&right);
        }
    }
    let file = std::io::BufWriter::new(std::fs::File::create(path)?);
    let mut encoder = png::Encoder::new(file, (2 * width) as u32, height as u32);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().map_err(std::io::Error::other)?;
    writer.write_image_data(&rgb).map_err(std::io::Error::other)?;
    Ok(())
}

/// A perceptually ordered map from dark blue (at the wall) through green to yellow.
fn colour_map(t: f32) -> [u8; 3] {
    const STOPS: [[f32; 3]; 5] =
        [[68.0, 1.0, 84.0], [59.0, 82.0, 139.0], [33.0, 145.0, 140.0], [94.0, 201.0, 98.0], [253.0, 231.0, 37.0]];
    let x = t * (STOPS.len() - 1) as f32;
    let i = (x.floor() as usize).min(STOPS.len() - 2);
    let f = x - i as f32;
    [0, 1, 2].map(|c| (STOPS[i][c] + (STOPS[i + 1][c] - STOPS[i][c]) * f) as u8)
}

/// The axial slice showing the most internal airway: the one with the most air voxels
/// that have tissue on both sides along x (air inside the body, not around it).
pub fn most_interior_air_slice(sdf: &Volume<f32>) -> usize {
    let [nx, ny, nz] = sdf.dims;
    (0..nz)
        .max_by_key(|&k| {
            let mut count = 0;
            for j in 0..ny {
                let row = &sdf.data[sdf.index(0, j, k)..sdf.index(0, j, k) + nx];
                let (Some(first), Some(last)) =
                    (row.iter().position(|&d| d <= 0.0), row.iter().rposition(|&d| d <= 0.0))
                else {
                    continue;
                };
                count += row[first..last].iter().filter(|&&d| d > 0.0).count();
            }
            count
        })
        .unwrap_or(nz / 2)
}
