//! How long the scan's wall takes: building the isosurface, its exact distance at every
//! voxel ([`Isosurface::voxel_distances`], exact within the training band: 21 mm of air,
//! 6 mm of tissue), and single exact queries at air voxels within 20 mm of the wall, on
//! CThead and the small head phantom, and with `large` on the large phantom (512 x 512 x
//! 350 voxels, the source method's scale) too. Run on 2 cores:
//!
//!     cargo bench -p ct-volume --bench wall [-- large]

use std::time::Instant;

use ct_volume::isosurface::{ExactBand, Isosurface};
use ct_volume::mask::MaskSettings;
use ct_volume::phantom::{head_phantom, PhantomSettings};
use ct_volume::sample_data::require;
use ct_volume::CtScan;

const BAND: ExactBand = ExactBand { air_m: 0.021, tissue_m: 0.006 };

fn main() {
    println!(
        "scan              voxels     cells     triangles  build s  voxel distances s  queries  us a query (1 thread)"
    );
    let cthead = require("cthead.nii.gz").map(|path| ct_volume::load_scan(&path).expect("CThead reads").0);
    let large = std::env::args().any(|a| a == "large").then(|| head_phantom(&PhantomSettings::large()));
    for (name, scan) in [
        ("CThead", cthead),
        ("phantom (small)", Some(head_phantom(&PhantomSettings::small()))),
        ("phantom (large)", large),
    ] {
        if let Some(scan) = scan {
            measure(name, &scan);
        }
    }
}

fn measure(name: &str, scan: &CtScan) {
    let started = Instant::now();
    let surface = Isosurface::new(scan, &MaskSettings::default()).expect("the scan has a wall");
    let build_s = started.elapsed().as_secs_f64();
    let (cells, triangles) = surface.counts();
    let started = Instant::now();
    let grid = surface.voxel_distances(BAND);
    let grid_s = started.elapsed().as_secs_f64();
    // Every 50th air voxel of the band, searched one at a time.
    let [nx, ny, _] = scan.dims;
    let points: Vec<[f64; 3]> = (0..grid.len())
        .filter(|&v| grid[v] > 0.0 && grid[v] <= 0.02)
        .step_by(50)
        .map(|v| scan.affine.to_patient([v % nx, (v / nx) % ny, v / (nx * ny)].map(|x| x as f64)))
        .collect();
    let started = Instant::now();
    let mut checksum = 0.0;
    for &p in &points {
        checksum += surface.distance(p).distance;
    }
    let query_us = started.elapsed().as_secs_f64() * 1e6 / points.len().max(1) as f64;
    assert!(checksum.is_finite());
    println!(
        "{name:<17} {:>9} {cells:>9} {triangles:>12} {build_s:>8.2} {grid_s:>18.2} {:>8} {query_us:>9.1}",
        grid.len(),
        points.len()
    );
}
