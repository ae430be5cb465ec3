//! How long a clinical-size gantry-tilted DICOM series takes to load and correct (issue
//! 29: 512 x 512 x 350 in under 10 s on this machine kind). The series is headsq's first
//! slice as a template, rewritten at 512 x 512 pixels of 0.5 mm, 350 slices of 0.625 mm
//! with a 10 degree tilt (each slice moved 0.110 mm along y), written once to a
//! temporary folder; then `read_series` is timed over three runs.
//!
//!     cargo bench -p ct-volume --bench tilted_series

use std::time::Instant;

use ct_volume::dicom::read_series;
use ct_volume::sample_data::require;
use dicom_core::{DataElement, PrimitiveValue, VR};
use dicom_dictionary_std::tags;

const SIZE: usize = 512;
const SLICES: usize = 350;
const PIXEL_MM: f64 = 0.5;
const GAP_MM: f64 = 0.625;
const TILT_DEGREES: f64 = 10.0;

fn main() {
    let Some(headsq) = require("headsq-dicom") else { return };
    let template = std::fs::read_dir(&headsq).unwrap().map(|e| e.unwrap().path()).min().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let shear_mm = GAP_MM * TILT_DEGREES.to_radians().tan();
    let started = Instant::now();
    for k in 0..SLICES {
        let mut obj = dicom_object::open_file(&template).unwrap();
        let z = -GAP_MM * k as f64;
        let position = format!("0\\{}\\{z}", shear_mm * k as f64);
        // A head-sized ellipse of water in air, so the volume has a wall.
        let pixels: Vec<i16> = (0..SIZE * SIZE)
            .map(|n| {
                let (x, y) = ((n % SIZE) as f64 / SIZE as f64 - 0.5, (n / SIZE) as f64 / SIZE as f64 - 0.5);
                if (x / 0.4).powi(2) + (y / 0.45).powi(2) < 1.0 {
                    40
                } else {
                    -1000
                }
            })
            .collect();
        for (tag, vr, value) in [
            (tags::ROWS, VR::US, PrimitiveValue::from(SIZE as u16)),
            (tags::COLUMNS, VR::US, PrimitiveValue::from(SIZE as u16)),
            (tags::PIXEL_SPACING, VR::DS, PrimitiveValue::from(format!("{PIXEL_MM}\\{PIXEL_MM}"))),
            (tags::IMAGE_POSITION_PATIENT, VR::DS, PrimitiveValue::from(position)),
            (tags::PIXEL_REPRESENTATION, VR::US, PrimitiveValue::from(1u16)),
            (tags::RESCALE_INTERCEPT, VR::DS, PrimitiveValue::from("0")),
            (tags::GANTRY_DETECTOR_TILT, VR::DS, PrimitiveValue::from(format!("{TILT_DEGREES}"))),
            (tags::PIXEL_DATA, VR::OW, PrimitiveValue::I16(pixels.into())),
        ] {
            obj.put(DataElement::new(tag, vr, value));
        }
        obj.write_to_file(dir.path().join(format!("IM{k:04}.dcm"))).unwrap();
    }
    println!(
        "wrote    {SLICES} slices of {SIZE} x {SIZE}, tilt {TILT_DEGREES} degrees, in {:.1} s",
        started.elapsed().as_secs_f64()
    );
    let mut seconds = Vec::new();
    for _ in 0..3 {
        let started = Instant::now();
        let (scan, report) = read_series(dir.path(), None).unwrap();
        seconds.push(started.elapsed().as_secs_f64());
        assert_eq!(scan.dims, [SIZE, SIZE, SLICES]);
        assert!(report.gantry_tilt_degrees.is_some_and(|d| (d - TILT_DEGREES).abs() < 0.01), "{report:?}");
    }
    seconds.sort_by(f64::total_cmp);
    println!(
        "read     {SIZE} x {SIZE} x {SLICES}, tilt corrected: median {:.2} s (min {:.2}, max {:.2}; target < 10 s)",
        seconds[1], seconds[0], seconds[2]
    );
}
