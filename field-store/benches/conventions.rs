//! How far the voxel conventions of the distance transform are from the sub-voxel wall
//! (issue 33, item 4), run with `cargo bench -p field-store --bench conventions`: on
//! CThead (from `TELEFIELD_DATA` or `../shared/data/ct`) and on the small head phantom,
//! the box convention (what fields learn) and the centre convention (scipy's, `edt`'s)
//! against the exact distance to the threshold isosurface of the interpolated scan
//! (`neural_field::WallField`), over the air voxels within 20 mm of the wall.

use std::path::PathBuf;
use std::time::Instant;

use ct_volume::mask::MaskSettings;
use ct_volume::phantom::{head_phantom, PhantomSettings};
use field_store::sdf::{compare_conventions, ConventionError};

fn main() {
    let data = std::env::var_os("TELEFIELD_DATA").map_or_else(|| PathBuf::from("../shared/data/ct"), PathBuf::from);
    let cthead = data.join("cthead.nii.gz");
    let mut scans = vec![("phantom (small)".to_owned(), head_phantom(&PhantomSettings::small()))];
    match ct_volume::load_scan(&cthead) {
        Ok((scan, _)) => scans.insert(0, ("CThead".to_owned(), scan)),
        Err(e) => println!("CThead skipped: {e}"),
    }
    println!("voxel conventions against the exact isosurface distance, air within 20 mm of the wall");
    println!("scan              spacing (mm)          voxels   convention   |error| mean / p99 / max mm   bias mm   over max mm   seconds");
    for (name, scan) in scans {
        let start = Instant::now();
        let report = compare_conventions(&scan, &MaskSettings::default(), 0.02).expect("a scan with a wall");
        let seconds = start.elapsed().as_secs_f64();
        let s = scan.affine.spacing().map(|v| v * 1e3);
        let spacing = format!("{:.2} x {:.2} x {:.2}", s[0], s[1], s[2]);
        for (convention, e) in [("box", report.boundary), ("centre", report.centre)] {
            println!("{name:<17} {spacing:<20} {:>8}   {convention:<10}   {}   {seconds:.1}", e.voxels, row(&e));
        }
    }
}

fn row(e: &ConventionError) -> String {
    format!(
        "{:.3} / {:.3} / {:.3}          {:+.3}    {:.3}",
        e.mean_m * 1e3,
        e.p99_m * 1e3,
        e.max_m * 1e3,
        e.bias_m * 1e3,
        e.overestimate_max_m * 1e3
    )
}
