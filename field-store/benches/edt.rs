//! Benchmark of the signed EDT (issue: CT scans to signed distance fields), run with
//! `cargo bench -p field-store --bench edt`:
//! - a 256 x 512 x 512 air mask (the head phantom at 512 x 512 x 256 voxels), timed for
//!   both metrics, with the peak memory the transform allocates (a counting allocator);
//! - the same mask handed to `benches/compare_edt.py`, which times the Python `edt`
//!   package (`edt.sdf`, parallel=2) and scipy in child processes on this machine, and
//!   checks that our centre-metric result equals `edt.sdf`'s;
//! - CThead end to end: read, mask, distance, write.
//!
//! Set `EDT_BENCH_SKIP_PYTHON=1` to skip the comparison.

use std::alloc::{GlobalAlloc, Layout, System};
use std::io::Write;
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use ct_volume::mask::{air_mask, MaskSettings};
use ct_volume::phantom::{head_phantom, PhantomSettings};
use distance_transform::{signed_distance, Metric};

/// Counts live and peak heap bytes.
struct Counting;
static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            let now = LIVE.fetch_add(layout.size(), Ordering::Relaxed) + layout.size();
            PEAK.fetch_max(now, Ordering::Relaxed);
        }
        p
    }
    unsafe fn dealloc(&self, p: *mut u8, layout: Layout) {
        unsafe { System.dealloc(p, layout) };
        LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

fn mib(bytes: usize) -> f64 {
    bytes as f64 / (1024.0 * 1024.0)
}

fn write_npy(path: &Path, descr: &str, shape: [usize; 3], bytes: &[u8]) -> std::io::Result<()> {
    let mut header = format!(
        "{{'descr': '{descr}', 'fortran_order': False, 'shape': ({}, {}, {}), }}",
        shape[0], shape[1], shape[2]
    );
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
    f.write_all(b"\x93NUMPY\x01\x00")?;
    f.write_all(&(header.len() as u16).to_le_bytes())?;
    f.write_all(header.as_bytes())?;
    f.write_all(bytes)
}

fn main() {
    // `cargo bench` passes `--bench`; nothing else to parse.
    let threads = rayon::current_num_threads();
    println!("signed EDT benchmark, {threads} threads");
    let settings = PhantomSettings { dims: [512, 512, 256], ..PhantomSettings::large() };
    let scan = head_phantom(&settings);
    let (mask, stats) = air_mask(&scan, &MaskSettings::default());
    drop(scan);
    let spacing = mask.affine.spacing().map(|s| s * 1e3);
    println!(
        "mask 256 x 512 x 512 (z, y, x), spacing {:.3} x {:.3} x {:.3} mm, {:.1} % air",
        spacing[0],
        spacing[1],
        spacing[2],
        100.0 * stats.air_voxels as f64 / mask.len() as f64
    );

    let mut centre = Vec::new();
    for metric in [Metric::Centre, Metric::Boundary] {
        let mut times = Vec::new();
        let mut peak = 0;
        for _ in 0..3 {
            let base = LIVE.load(Ordering::Relaxed);
            PEAK.store(base, Ordering::Relaxed);
            let start = Instant::now();
            let d = signed_distance(&mask.data, mask.dims, spacing, metric).expect("valid mask");
            times.push(start.elapsed().as_secs_f64());
            peak = PEAK.load(Ordering::Relaxed) - base;
            if metric == Metric::Centre {
                centre = d;
            }
        }
        times.sort_by(f64::total_cmp);
        println!(
            "ours {metric:?}: median {:.3} s (min {:.3}, max {:.3}), allocated {:.0} MiB (+ the {:.0} MiB mask)",
            times[1],
            times[0],
            times[2],
            mib(peak),
            mib(mask.len())
        );
    }

    if std::env::var("EDT_BENCH_SKIP_PYTHON").is_err() {
        let dir = std::env::temp_dir().join("telefield-edt-bench");
        std::fs::create_dir_all(&dir).expect("temp dir");
        let mask_bytes: Vec<u8> = mask.data.iter().map(|&a| a as u8).collect();
        let shape = [mask.dims[2], mask.dims[1], mask.dims[0]];
        write_npy(&dir.join("mask.npy"), "|u1", shape, &mask_bytes).expect("write mask");
        let ours: Vec<u8> = centre.iter().flat_map(|v| v.to_le_bytes()).collect();
        write_npy(&dir.join("ours.npy"), "<f4", shape, &ours).expect("write result");
        drop(ours);
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/compare_edt.py");
        let anisotropy = format!("{},{},{}", spacing[2], spacing[1], spacing[0]);
        let status = std::process::Command::new("python3").arg(script).arg(&dir).arg(anisotropy).status();
        match status {
            Ok(s) if s.success() => {}
            other => println!("python comparison did not run: {other:?}"),
        }
        let _ = std::fs::remove_dir_all(&dir);
    }

    match ct_volume::sample_data::ct_dir() {
        Ok(dir) => cthead_end_to_end(&dir.join("cthead.nii.gz")),
        Err(reason) => println!("CThead skipped: {reason}"),
    }
}

fn cthead_end_to_end(path: &Path) {
    let out = std::env::temp_dir().join("telefield-cthead-sdf.nii.gz");
    let start = Instant::now();
    let (scan, _) = ct_volume::load_scan(path).expect("CThead loads");
    let read = start.elapsed().as_secs_f64();
    let result = field_store::sdf::scan_to_sdf(&scan, &Default::default()).expect("CThead field");
    let t = Instant::now();
    ct_volume::nifti_io::write_nifti_f32(&out, &result.sdf, 1e3, "bench").expect("write");
    let write = t.elapsed().as_secs_f64();
    println!(
        "CThead end to end: {:.2} s (read {read:.2}, mask {:.2}, distance {:.2}, write {write:.2})",
        start.elapsed().as_secs_f64(),
        result.mask_seconds,
        result.distance_seconds
    );
    let _ = std::fs::remove_file(out);
}
