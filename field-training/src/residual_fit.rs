//! Fitting the fast model's sparse residual ([`neural_field::residual`]) to a trained
//! network: the band voxels it misses most, in the 4 x 4 x 4-voxel blocks that hold
//! them, the worst blocks first up to a budget, each voxel set to what the network
//! misses there (the residual is exact at voxel centres). Training's work, so here and
//! not in the crate the follower queries with.

use neural_field::residual::{
    block_corner, block_of, voxel_in_block, SparseResidual, BLOCK_BYTES, BLOCK_EDGE, BLOCK_VOXELS,
};
use neural_field::SdfVolume;
use rayon::prelude::*;

/// Which blocks to store when fitting a residual.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ResidualSettings {
    /// Store every block holding a band voxel the network misses by more than this,
    /// voxels.
    pub threshold_voxels: f64,
    /// At most this many blocks (132 bytes each), the worst first, or one per
    /// `band_voxels_per_block` band voxels where that is more ([`ResidualSettings::cap`]).
    pub max_blocks: usize,
    /// Capacity that follows the band: a band of `n` voxels may store up to
    /// `n / band_voxels_per_block` blocks when that is more than `max_blocks` (0: the cap
    /// is `max_blocks` whatever the band).
    pub band_voxels_per_block: usize,
}

/// The most a residual may follow its band: a block per 64 band voxels, as many as a
/// block holds (more would store more voxels than the band has).
pub const MIN_BAND_VOXELS_PER_BLOCK: usize = BLOCK_VOXELS;

impl ResidualSettings {
    /// How many blocks a band of `band_voxels` voxels may store.
    pub fn cap(&self, band_voxels: usize) -> usize {
        match self.band_voxels_per_block {
            0 => self.max_blocks,
            per => self.max_blocks.max(band_voxels / per),
        }
    }
}

/// The default: CThead's 60 s network (19266 steps) had 20369 blocks over 0.25 voxel;
/// the worst 4096 (0.54 MB, the model 3.66 MB in all, under its 4 MB target) took the
/// band's max error 0.545 -> 0.334 voxel and its mean 0.078 -> 0.068, off the grid the
/// max 0.484, at a band gradient error of 0.168 against 0.164 (a trilinear residual's
/// gradient is one-sided at the voxel centres).
///
/// Beyond CThead's band the cap grows with the band, a block per 2048 band voxels: the
/// large phantom (512 x 512 x 350, 19.4 M band voxels) had 8216 to 9224 blocks over 0.25
/// voxel at 60 s, and with 4096 of them stored kept 0.376 voxel where none was, with
/// all stored 0.25 (the network's own band max was 1.3 voxel). Its cap is 9472 blocks
/// (1.25 MB, the model under 5 MB of its 12 MB target); CThead's band keeps 4096.
pub const DEFAULT_RESIDUAL: ResidualSettings =
    ResidualSettings { threshold_voxels: 0.25, max_blocks: 4096, band_voxels_per_block: 2048 };

/// What fitting a residual found and stored.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ResidualFit {
    /// The settings' threshold, voxels.
    pub threshold_voxels: f64,
    /// Band voxels the network missed by more than the threshold.
    pub voxels_over: usize,
    /// Blocks holding them.
    pub blocks_over: usize,
    pub blocks_stored: usize,
    /// The network's band max error, and the largest left in blocks not stored, voxels.
    pub network_max_voxels: f64,
    pub unstored_max_voxels: f64,
}

impl ResidualFit {
    /// One line for a training summary.
    pub fn describe(&self) -> String {
        format!(
            "residual: {} of the {} blocks over {} voxel stored ({:.0} kB; {} band voxels over), network band max {:.3} voxel, {:.3} left where none is stored",
            self.blocks_stored,
            self.blocks_over,
            self.threshold_voxels,
            (self.blocks_stored * BLOCK_BYTES) as f64 / 1e3,
            self.voxels_over,
            self.network_max_voxels,
            self.unstored_max_voxels
        )
    }
}

/// Fits a residual for `distance` (the network, metres at a patient point) against
/// `volume` on the band voxels `band`: the blocks over the threshold get, at each of
/// their voxels, the volume's distance minus the network's, rounded to half precision
/// as stored. Uses every rayon thread.
pub fn fit(
    volume: &SdfVolume,
    band: &[u32],
    settings: &ResidualSettings,
    distance: impl Fn([f64; 3]) -> f64 + Sync,
) -> Result<(SparseResidual, ResidualFit), String> {
    let voxel = volume.voxel_size();
    let block_dims = volume.dims.map(|n| n.div_ceil(BLOCK_EDGE));
    let error_at = |[i, j, k]: [usize; 3]| {
        let index = volume.index(i, j, k);
        volume.data[index] as f64 - distance(volume.position([i as f64, j as f64, k as f64]))
    };
    // Every band voxel over the threshold, as (block, error in voxels).
    let (mut over, network_max) = band
        .par_chunks(4096)
        .map(|chunk| {
            let mut over = Vec::new();
            let mut max = 0f64;
            for &index in chunk {
                let ijk = volume.voxel_of(index as usize);
                let e = error_at(ijk).abs() / voxel;
                max = max.max(e);
                if e > settings.threshold_voxels {
                    over.push((block_of(ijk, block_dims) as u32, e));
                }
            }
            (over, max)
        })
        .reduce(
            || (Vec::new(), 0.0),
            |mut a, b| {
                a.0.extend(b.0);
                (a.0, a.1.max(b.1))
            },
        );
    let voxels_over = over.len();
    // One entry per block, its worst voxel's error.
    over.sort_by(|a, b| a.0.cmp(&b.0).then(b.1.total_cmp(&a.1)));
    over.dedup_by_key(|e| e.0);
    let blocks_over = over.len();
    over.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    let cap = settings.cap(band.len());
    let unstored_max = over.get(cap).map_or(settings.threshold_voxels.min(network_max), |e| e.1);
    over.truncate(cap);
    let mut blocks: Vec<u32> = over.iter().map(|e| e.0).collect();
    blocks.sort_unstable();
    let values: Vec<f32> = blocks
        .par_iter()
        .flat_map_iter(|&b| {
            let corner = block_corner(b, block_dims);
            (0..BLOCK_VOXELS).map(move |local| {
                let offset = voxel_in_block(local);
                let ijk = [0, 1, 2].map(|a| corner[a] + offset[a]);
                if (0..3).all(|a| ijk[a] < volume.dims[a]) {
                    half::f16::from_f64(error_at(ijk)).to_f32()
                } else {
                    0.0
                }
            })
        })
        .collect();
    let fit = ResidualFit {
        threshold_voxels: settings.threshold_voxels,
        voxels_over,
        blocks_over,
        blocks_stored: blocks.len(),
        network_max_voxels: network_max,
        unstored_max_voxels: unstored_max,
    };
    Ok((SparseResidual::new(volume.dims, volume.bounds(), blocks, values)?, fit))
}

#[cfg(test)]
mod tests {
    use super::*;
    use neural_field::sdf_volume::testing::sphere;

    /// The sphere volume's exact distance plus a bump of `height` metres around `centre`.
    fn bumped(volume: &SdfVolume, centre: [f64; 3], height: f64) -> impl Fn([f64; 3]) -> f64 + Sync + '_ {
        move |p: [f64; 3]| {
            let r2: f64 = (0..3).map(|a| (p[a] - centre[a]).powi(2)).sum();
            let (d, _) = volume.trilinear(volume.voxel_index(p));
            d + height * (-r2 / (2.0 * 0.003f64.powi(2))).exp()
        }
    }

    #[test]
    fn the_cap_follows_the_band_above_its_floor() {
        let settings = ResidualSettings { threshold_voxels: 0.25, max_blocks: 4096, band_voxels_per_block: 2048 };
        assert_eq!(settings.cap(3_000_000), 4096, "a CThead-size band keeps the floor");
        assert_eq!(settings.cap(19_398_656), 9472, "the large phantom's band");
        assert_eq!(ResidualSettings { band_voxels_per_block: 0, ..settings }.cap(19_398_656), 4096);
        // The sphere's band, a block per half of it: two of its blocks over the threshold
        // are stored where the floor alone would store one.
        let volume = sphere(24, 0.002, 0.018);
        let band = volume.band_voxels(0.01);
        let network = bumped(&volume, [0.0151, 0.0013, 0.0007], 0.0012);
        let following =
            ResidualSettings { threshold_voxels: 0.05, max_blocks: 1, band_voxels_per_block: band.len() / 2 };
        let (residual, fit) = fit(&volume, &band, &following, &network).unwrap();
        assert!(fit.blocks_over > 2, "{fit:?}");
        assert_eq!((residual.blocks().len(), fit.blocks_stored), (2, 2), "{fit:?}");
    }

    #[test]
    fn a_fitted_residual_brings_every_band_voxel_within_the_threshold() {
        let volume = sphere(24, 0.002, 0.018);
        let band = volume.band_voxels(0.01);
        // A bump of up to 0.6 voxel (1.2 mm) near the wall at +x.
        let network = bumped(&volume, [0.0151, 0.0013, 0.0007], 0.0012);
        let settings = ResidualSettings { threshold_voxels: 0.05, max_blocks: 1000, band_voxels_per_block: 0 };
        let (residual, fit) = fit(&volume, &band, &settings, &network).unwrap();
        assert!(fit.network_max_voxels > 0.5, "{fit:?}");
        assert!(fit.blocks_stored > 1 && fit.blocks_stored == fit.blocks_over, "{fit:?}");
        assert!(fit.voxels_over >= fit.blocks_over);
        let worst_after = |residual: &SparseResidual| {
            let mut worst = 0f64;
            for &index in &band {
                let [i, j, k] = volume.voxel_of(index as usize);
                let p = volume.position([i as f64, j as f64, k as f64]);
                let (mut d, mut g) = (network(p), [0.0; 3]);
                residual.add_to(p, &mut d, &mut g);
                worst = worst.max((d - volume.data[index as usize] as f64).abs() / 0.002);
            }
            worst
        };
        let worst = worst_after(&residual);
        assert!(worst <= 0.05 + 1e-6, "worst band error after the fit: {worst} voxel");
        assert_eq!(residual.stored_bytes(), fit.blocks_stored * 132);

        // Capped at one block: the worst one is stored, and the fit says what is left.
        let capped = ResidualSettings { threshold_voxels: 0.05, max_blocks: 1, band_voxels_per_block: 0 };
        let (one, fit_one) = super::fit(&volume, &band, &capped, &network).unwrap();
        assert_eq!((one.blocks().len(), fit_one.blocks_over), (1, fit.blocks_over));
        let left = worst_after(&one);
        assert!(left > 0.05 && left < fit.network_max_voxels, "{left}");
        assert!((fit_one.unstored_max_voxels - left).abs() < 1e-6, "{fit_one:?} against {left}");
    }
}
