//! The scan's own wall as a distance field: the exact distance to the threshold
//! isosurface of the scan's interpolation ([`ct_volume::isosurface`]), behind the same
//! query interface as the learned fields, so clearance can be judged and fields
//! certified ([`crate::eval::evaluate_against_wall`]) against where the scan shows the
//! wall rather than a voxel convention.

use ct_volume::isosurface::{ExactBand, Isosurface};
use ct_volume::mask::MaskSettings;
use ct_volume::CtScan;

use crate::sdf_volume::{SdfVolumeError, WALL_EXACT_BAND};
use crate::{Bounds, DistanceField, SdfVolume};

/// The isosurface distance of one scan.
#[derive(Debug, Clone)]
pub struct WallField {
    surface: Isosurface,
    bounds: Bounds,
    affine: ct_volume::Affine,
    dims: [usize; 3],
}

impl WallField {
    pub fn new(scan: &CtScan, mask: &MaskSettings) -> Result<Self, SdfVolumeError> {
        if mask.open_voxels > 0 || mask.close_voxels > 0 {
            return Err(SdfVolumeError::Morphology);
        }
        let surface = Isosurface::new(scan, mask)?;
        let last = scan.dims.map(|n| (n - 1) as f64);
        let bounds = Bounds { min: scan.affine.origin, max: scan.affine.to_patient(last) };
        Ok(Self { surface, bounds, affine: scan.affine, dims: scan.dims })
    }

    /// The wall's signed distance at every voxel of the scan, exact within
    /// [`WALL_EXACT_BAND`] ([`Isosurface::voxel_distances`]): what fields learn from.
    pub fn volume(&self) -> Result<SdfVolume, SdfVolumeError> {
        self.volume_exact_within(WALL_EXACT_BAND)
    }

    /// [`Self::volume`], exact only within `band` (the cost is the exact search there):
    /// for a view of the wall near it, not for training.
    pub fn volume_exact_within(&self, band: ExactBand) -> Result<SdfVolume, SdfVolumeError> {
        let data = self.surface.voxel_distances(band);
        let mut volume = SdfVolume::new(ct_volume::Volume { dims: self.dims, data, affine: self.affine }, None)?;
        volume.wall_exact = Some(band);
        Ok(volume)
    }

    pub fn surface(&self) -> &Isosurface {
        &self.surface
    }
}

impl DistanceField for WallField {
    fn bounds(&self) -> Bounds {
        self.bounds
    }

    /// The signed distance and its gradient, the unit vector from the wall's nearest
    /// point (away from the wall in air, towards it in tissue).
    fn eval_inside(&self, p: [f64; 3]) -> (f64, [f64; 3]) {
        with_gradient(p, self.surface.distance(p))
    }
}

impl WallField {
    /// [`DistanceField::eval_inside`], given that some point of the wall lies within
    /// `bound` of `p` ([`Isosurface::distance_within`]): the same answer, sooner.
    pub fn eval_within(&self, p: [f64; 3], bound: f64) -> (f64, [f64; 3]) {
        with_gradient(p, self.surface.distance_within(p, bound))
    }
}

/// The wall's exact distance wherever it matters for clearance, at the grid's cost
/// elsewhere: a judge for closed-loop simulations, whose every step asks dozens of points
/// (searching the wall at every one took 45 s of the S8 test).
///
/// Why it is exact below [`Self::exact_below_m`]: the grid interpolates the wall's exact
/// distance at the voxels trilinearly, a convex combination of a cell's corners; the
/// distance is 1-Lipschitz, so each corner's value is within the cell's diagonal of the
/// distance at the point, and so is the grid's. A point whose distance is below
/// `exact_below_m` therefore has a grid value below `exact_below_m + diagonal`, and every
/// such point is asked of the wall, with `|grid| + diagonal` as its search bound. The
/// argument needs the corners' values exact: they lie within `exact_below_m + diagonal`
/// of the wall, inside the volume's exact band by construction (in tissue likewise, to a
/// depth of the band's less a diagonal). Beyond, the answer is the grid's, which is above
/// `exact_below_m` there.
pub struct ExactNearWall<'a> {
    wall: &'a WallField,
    grid: crate::GridField,
    diagonal_m: f64,
    air_m: f64,
    tissue_m: f64,
}

impl<'a> ExactNearWall<'a> {
    /// The judge of `wall`, with `volume` its distance at the voxels (exact within the
    /// band it records, as [`WallField::volume`] makes it), exact below `exact_below_m`
    /// in air (at most the band's less a voxel diagonal: the wall is searched only that
    /// far, which is what a judge costs) and in tissue to the band's depth less a diagonal.
    pub fn new(wall: &'a WallField, volume: SdfVolume, exact_below_m: f64) -> Result<Self, SdfVolumeError> {
        let band = volume.wall_exact.ok_or(SdfVolumeError::NotExact)?;
        let diagonal_m = volume.spacing.iter().map(|s| s * s).sum::<f64>().sqrt();
        let (air_m, tissue_m) = (exact_below_m.min(band.air_m - diagonal_m), band.tissue_m - diagonal_m);
        if air_m <= 0.0 || tissue_m <= 0.0 {
            return Err(SdfVolumeError::NotExact);
        }
        Ok(Self { wall, grid: crate::GridField::new(volume), diagonal_m, air_m, tissue_m })
    }

    /// Distances in air below this are the wall's exact ones, metres; above, the grid's,
    /// within a voxel diagonal of the truth.
    pub fn exact_below_m(&self) -> f64 {
        self.air_m
    }

    /// Depths in tissue below this are the wall's exact ones, metres (a point's side of
    /// the wall is exact at any depth below it).
    pub fn exact_depth_below_m(&self) -> f64 {
        self.tissue_m
    }
}

impl ExactNearWall<'_> {
    /// The judged distance and gradient at `p`, and the wall's nearest point where the
    /// wall was searched. `near` is a point of the wall close to `p` if the caller has
    /// one (the previous point's nearest, along a finely sampled tool): the distance to
    /// it bounds the search from above, so the search opens only a few cells.
    fn judge(&self, p: [f64; 3], near: Option<[f64; 3]>) -> ((f64, [f64; 3]), Option<[f64; 3]>) {
        let (d, g) = self.grid.eval_inside(p);
        if d >= self.air_m + self.diagonal_m || d <= -(self.tissue_m + self.diagonal_m) {
            return ((d, g), None);
        }
        let sure = d.abs() + self.diagonal_m;
        let wall = match near {
            Some(q) => self.wall.surface.distance_within(p, sure.min(distance(p, q))),
            // The grid is usually far closer to the truth than its bound: a search that
            // small first (the cost grows with the cube of the radius), the sure bound
            // only where it finds no wall.
            None => match self.wall.surface.distance_if_within(p, d.abs() + GUESS_SHARE * self.diagonal_m) {
                Some(wall) => wall,
                None => self.wall.surface.distance_within(p, sure),
            },
        };
        (with_gradient(p, wall), Some(wall.nearest))
    }
}

impl DistanceField for ExactNearWall<'_> {
    fn bounds(&self) -> Bounds {
        self.wall.bounds
    }

    fn eval_inside(&self, p: [f64; 3]) -> (f64, [f64; 3]) {
        self.judge(p, None).0
    }

    /// Each point in turn, each one's nearest wall point bounding the next one's search:
    /// a tool's axis is sampled a fraction of a millimetre apart.
    fn query(
        &self,
        points: &[[f64; 3]],
        distances: &mut [f64],
        gradients: &mut [[f64; 3]],
    ) -> Result<(), crate::QueryError> {
        crate::check_batch(points, distances, gradients)?;
        let bounds = self.bounds();
        let mut near = None;
        for ((p, d), g) in points.iter().zip(distances.iter_mut()).zip(gradients.iter_mut()) {
            (*d, *g) = crate::conservative(&bounds, *p, |q| {
                let (answer, nearest) = self.judge(q, near);
                near = nearest;
                answer
            });
        }
        Ok(())
    }
}

fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    [0, 1, 2].map(|i| (a[i] - b[i]) * (a[i] - b[i])).iter().sum::<f64>().sqrt()
}

/// How much of a voxel diagonal past the grid's value [`ExactNearWall`] searches first.
const GUESS_SHARE: f64 = 0.2;

/// The distance and the unit vector from the wall's nearest point (away from the wall
/// in air, towards it in tissue).
fn with_gradient(p: [f64; 3], wall: ct_volume::isosurface::WallDistance) -> (f64, [f64; 3]) {
    let away = [0, 1, 2].map(|a| p[a] - wall.nearest[a]);
    let length = (away[0] * away[0] + away[1] * away[1] + away[2] * away[2]).sqrt();
    if length == 0.0 {
        return (0.0, [0.0; 3]);
    }
    let sign = wall.distance.signum();
    (wall.distance, away.map(|v| sign * v / length))
}

#[cfg(test)]
mod tests {
    use super::*;
    use ct_volume::exact::{scan, ExactShape, ScannerSettings};

    #[test]
    fn the_judge_answers_the_wall_exactly_near_it_and_the_grid_far_from_it() {
        let ct = scan(ExactShape::Tube, &ScannerSettings { spacing_m: [0.001; 3], noise_hu: 0.0, seed: 1 });
        let wall = WallField::new(&ct, &MaskSettings::default()).unwrap();
        let judge = ExactNearWall::new(&wall, wall.volume().unwrap(), 1.0).unwrap();
        let grid = crate::GridField::new(wall.volume().unwrap());
        let exact_below = judge.exact_below_m();
        let exact_depth = judge.exact_depth_below_m();
        assert!(exact_below > 0.019 && exact_depth > 0.004, "{exact_below} {exact_depth}");
        // Points off the grid across the tube, from tissue to its axis.
        let (mut near, mut differed) = (0, 0);
        for i in 0..400 {
            let t = i as f64 / 400.0;
            let p = [0.0123 * (1.0 - t) - 0.0011, 0.0007 + 0.003 * t, 0.0031 * t - 0.0013];
            let (judged, _) = judge.eval_inside(p);
            let (exact, _) = wall.eval_inside(p);
            if exact < exact_below && exact > -exact_depth {
                near += 1;
                assert_eq!(judged, exact, "at {p:?}");
                differed += usize::from(grid.eval_inside(p).0 != exact);
            }
        }
        // It judged many points near the wall, where the grid alone would have differed.
        assert!(near > 300 && differed > 100, "{near} near, {differed} where the grid differs");
        // Asked as a batch (each point's search bounded by its neighbour's nearest wall
        // point), the answers are the same.
        let line: Vec<[f64; 3]> = (0..400)
            .map(|i| {
                let t = i as f64 / 400.0;
                [0.0123 * (1.0 - t) - 0.0011, 0.0007 + 0.003 * t, 0.0031 * t - 0.0013]
            })
            .collect();
        let (mut d, mut g) = (vec![0.0; line.len()], vec![[0.0; 3]; line.len()]);
        judge.query(&line, &mut d, &mut g).unwrap();
        for (i, p) in line.iter().enumerate() {
            assert_eq!((d[i], g[i]), judge.eval_inside(*p), "at {p:?}");
        }
        // A volume that does not say where it is exact cannot make a judge.
        let mut unknown = wall.volume().unwrap();
        unknown.wall_exact = None;
        assert!(ExactNearWall::new(&wall, unknown, 1.0).is_err());
    }

    #[test]
    fn the_wall_field_answers_the_exact_tube_s_distance_and_gradient() {
        let ct = scan(ExactShape::Tube, &ScannerSettings { spacing_m: [0.001; 3], noise_hu: 0.0, seed: 1 });
        let field = WallField::new(&ct, &MaskSettings::default()).unwrap();
        for p in [[0.001, 0.002, 0.0], [0.004, -0.002, 0.003], [0.0, 0.012, 0.0], [0.01, 0.0, -0.01]] {
            let exact = ExactShape::Tube.distance(p);
            let (d, g) = field.eval_inside(p);
            assert!((d - exact.distance).abs() < 2e-4, "at {p:?}: {d} against {}", exact.distance);
            // The wall is flat facets a fraction of a voxel across: the direction to the
            // nearest point of one is within 10 degrees of the curved tube's normal.
            let cos = (0..3).map(|a| g[a] * exact.gradient[a]).sum::<f64>();
            assert!(cos > 10f64.to_radians().cos(), "at {p:?}: gradient {g:?} against {:?}", exact.gradient);
        }
        // Beyond the scan: tissue, as every field answers there.
        let mut d = [0.0];
        field.query(&[[0.0, 0.0, 0.5]], &mut d, &mut [[0.0; 3]]).unwrap();
        assert!(d[0] < -0.4);
    }
}
