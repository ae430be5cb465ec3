//! Exactness against brute force on small random masks with random anisotropic spacing,
//! and the conventions a user relies on (signs, half-voxel boundary, empty classes).

use super::*;
use proptest::prelude::*;

/// Brute force: for each voxel, the minimum over all voxels of the other class of the
/// per-axis cost sum. O(n²), for small masks only.
fn brute_force(inside: &[bool], dims: Dims, spacing: [f64; 3], metric: Metric) -> Vec<f64> {
    let [nx, ny, nz] = dims;
    let cost = |d: i64, s: f64| {
        let d = d.unsigned_abs() as f64;
        let e = match metric {
            Metric::Centre => d,
            Metric::Boundary => (d - 0.5).max(0.0),
        };
        s * s * e * e
    };
    let mut out = vec![0.0; inside.len()];
    for z in 0..nz {
        for y in 0..ny {
            for x in 0..nx {
                let p = x + nx * (y + ny * z);
                let mut best = f64::INFINITY;
                for qz in 0..nz {
                    for qy in 0..ny {
                        for qx in 0..nx {
                            let q = qx + nx * (qy + ny * qz);
                            if inside[q] != inside[p] {
                                let d = cost(x as i64 - qx as i64, spacing[0])
                                    + cost(y as i64 - qy as i64, spacing[1])
                                    + cost(z as i64 - qz as i64, spacing[2]);
                                best = best.min(d);
                            }
                        }
                    }
                }
                let r = best.sqrt();
                out[p] = if inside[p] { r } else { -r };
            }
        }
    }
    out
}

fn assert_matches(fast: &[f32], exact: &[f64]) {
    for (i, (&a, &b)) in fast.iter().zip(exact).enumerate() {
        if b.is_infinite() {
            assert_eq!(a as f64, b, "voxel {i}");
        } else {
            let tol = 1e-5 * (1.0 + b.abs());
            assert!((a as f64 - b).abs() <= tol, "voxel {i}: fast {a}, exact {b}");
        }
    }
}

fn mask_strategy() -> impl Strategy<Value = (Vec<bool>, Dims, [f64; 3])> {
    (1usize..9, 1usize..9, 1usize..7, 0.05f64..0.95).prop_flat_map(|(nx, ny, nz, density)| {
        let n = nx * ny * nz;
        (
            proptest::collection::vec(proptest::bool::weighted(density), n),
            Just([nx, ny, nz]),
            [0.2f64..4.0, 0.2f64..4.0, 0.2f64..4.0],
        )
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(300))]

    #[test]
    fn boundary_metric_matches_brute_force((mask, dims, spacing) in mask_strategy()) {
        let fast = signed_distance(&mask, dims, spacing, Metric::Boundary).unwrap();
        assert_matches(&fast, &brute_force(&mask, dims, spacing, Metric::Boundary));
    }

    #[test]
    fn centre_metric_matches_brute_force((mask, dims, spacing) in mask_strategy()) {
        let fast = signed_distance(&mask, dims, spacing, Metric::Centre).unwrap();
        assert_matches(&fast, &brute_force(&mask, dims, spacing, Metric::Centre));
    }
}

#[test]
fn a_voxel_next_to_the_wall_is_half_a_voxel_away() {
    // One row: three air voxels, then tissue; spacing 2 mm along x.
    let mask = [true, true, true, false, false];
    let d = signed_distance(&mask, [5, 1, 1], [2.0, 1.0, 1.0], Metric::Boundary).unwrap();
    assert_eq!(d, vec![5.0, 3.0, 1.0, -1.0, -3.0]);
    let c = signed_distance(&mask, [5, 1, 1], [2.0, 1.0, 1.0], Metric::Centre).unwrap();
    assert_eq!(c, vec![6.0, 4.0, 2.0, -2.0, -4.0]);
}

#[test]
fn a_single_class_has_no_boundary() {
    let air = vec![true; 27];
    assert!(signed_distance(&air, [3, 3, 3], [1.0; 3], Metric::Boundary).unwrap().iter().all(|d| *d == f32::INFINITY));
    let tissue = vec![false; 27];
    assert!(signed_distance(&tissue, [3, 3, 3], [1.0; 3], Metric::Boundary)
        .unwrap()
        .iter()
        .all(|d| *d == f32::NEG_INFINITY));
}

#[test]
fn bad_input_is_an_error() {
    assert_eq!(
        signed_distance(&[true; 5], [2, 2, 2], [1.0; 3], Metric::Boundary),
        Err(EdtError::SizeMismatch { len: 5, dims: [2, 2, 2] })
    );
    assert!(matches!(
        signed_distance(&[true; 8], [2, 2, 2], [1.0, 0.0, 1.0], Metric::Boundary),
        Err(EdtError::BadSpacing { .. })
    ));
    assert!(matches!(
        signed_distance(&[true; 8], [2, 2, 2], [1.0, f64::NAN, 1.0], Metric::Boundary),
        Err(EdtError::BadSpacing { .. })
    ));
}

#[test]
fn a_larger_sphere_matches_the_analytic_distance() {
    // Air ball of radius 10 voxels: the box distance from a voxel centre is about the
    // analytic distance to the sphere less half a voxel (the wall lies between centres),
    // within the staircase error of the voxelised sphere.
    let n = 32;
    let c = 15.5;
    let mut mask = vec![false; n * n * n];
    for z in 0..n {
        for y in 0..n {
            for x in 0..n {
                let r = ((x as f64 - c).powi(2) + (y as f64 - c).powi(2) + (z as f64 - c).powi(2)).sqrt();
                mask[x + n * (y + n * z)] = r < 10.0;
            }
        }
    }
    let d = signed_distance(&mask, [n, n, n], [1.0; 3], Metric::Boundary).unwrap();
    let centre = 15 + n * (15 + n * 15);
    let analytic = 10.0 - (3.0f64 * 0.25).sqrt() - 0.5;
    assert!((d[centre] as f64 - analytic).abs() < 0.5, "{} vs {analytic}", d[centre]);
}
