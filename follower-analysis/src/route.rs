//! Finds the scripted operator's route in a scan by itself: the straight anterior
//! approach, in the mid-sagittal plane, that reaches furthest into air enclosed by
//! tissue (the mouth and oral cavity, or the pharynx behind it), and the walls around
//! its deepest point to push against. Pure: a distance volume in, a route out.
//!
//! The patient frame is the scan's (NIfTI RAS: +x left to right of the image, +y
//! anterior, +z superior), so the approach runs along -y. Air is "enclosed" where the
//! distance volume has tissue within [`ENCLOSURE_M`] on both sides along x and along z:
//! air in front of the face or under the chin is not, the oral cavity is.

use neural_field::SdfVolume;
use scripted_operator::Route;

use guidance::vec3::{self, V3};

/// How far tissue may be, on each side, for air to count as enclosed, metres.
pub const ENCLOSURE_M: f64 = 0.04;
/// Least enclosed length a route must reach, metres.
pub const MIN_ENCLOSED_M: f64 = 0.01;
/// How far beyond a wall the operator pushes, metres.
pub const PUSH_BEYOND_M: f64 = 0.01;

/// Why no route was found.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RouteError {
    #[error("the scan has no tissue")]
    NoTissue,
    #[error(
        "no anterior approach reaches {MIN_ENCLOSED_M} m into air enclosed by tissue (best {best_m:.4} m): the mouth \
         looks closed in this scan; give the route by hand"
    )]
    NoOpenAirway { best_m: f64 },
}

/// The route for a stick of `tool_length_m` whose surface must keep `clearance_m` from
/// tissue on the way in (tool radius plus a margin), starting where the tip has at least
/// `start_clearance_m` of air (as far as the field of view allows).
pub fn find_route(
    volume: &SdfVolume,
    tool_length_m: f64,
    clearance_m: f64,
    start_clearance_m: f64,
) -> Result<Route, RouteError> {
    let [nx, ny, nz] = volume.dims;
    let (mut lo, mut hi) = ([usize::MAX; 3], [0usize; 3]);
    for (index, &d) in volume.data.iter().enumerate() {
        if d <= 0.0 {
            let v = volume.voxel_of(index);
            for a in 0..3 {
                lo[a] = lo[a].min(v[a]);
                hi[a] = hi[a].max(v[a]);
            }
        }
    }
    if lo[0] == usize::MAX {
        return Err(RouteError::NoTissue);
    }
    let i = (lo[0] + hi[0]) / 2;
    let spacing = volume.spacing;
    let reach = [0, 1, 2].map(|a| (ENCLOSURE_M / spacing[a]).ceil() as usize);
    let tissue_along = |i: usize, j: usize, k: usize, axis: usize, forward: bool| -> bool {
        (1..=reach[axis]).any(|step| {
            let mut v = [i as isize, j as isize, k as isize];
            v[axis] += if forward { step as isize } else { -(step as isize) };
            let dims = [nx, ny, nz];
            if v[axis] < 0 || v[axis] as usize >= dims[axis] {
                return false;
            }
            volume.get(v[0] as usize, v[1] as usize, v[2] as usize) <= 0.0
        })
    };
    let enclosed = |j: usize, k: usize| {
        tissue_along(i, j, k, 0, true)
            && tissue_along(i, j, k, 0, false)
            && tissue_along(i, j, k, 2, true)
            && tissue_along(i, j, k, 2, false)
    };
    // Per axial level: walk from the anterior edge while the tool fits.
    let mut best: Option<(f64, usize, usize, usize)> = None; // (enclosed length, k, first enclosed j, deepest j)
    for k in lo[2]..=hi[2] {
        let mut first = None;
        let mut count = 0usize;
        let mut deepest = None;
        for j in (0..ny).rev() {
            if (volume.get(i, j, k) as f64) < clearance_m {
                break;
            }
            deepest = Some(j);
            if enclosed(j, k) {
                count += 1;
                first.get_or_insert(j);
            }
        }
        let length = count as f64 * spacing[1];
        if let (Some(first), Some(deepest)) = (first, deepest) {
            if best.is_none_or(|b| length > b.0) {
                best = Some((length, k, first, deepest));
            }
        }
    }
    let Some((length, k, first, deepest)) = best.filter(|b| b.0 >= MIN_ENCLOSED_M) else {
        return Err(RouteError::NoOpenAirway { best_m: best.map_or(0.0, |b| b.0) });
    };
    let at = |j: usize| volume.position([i as f64, j as f64, k as f64]);
    let entry = at(first);
    // The tip stops half a centimetre short of the deepest point the tool fits.
    let tip_deep = vec3::add(at(deepest), [0.0, 0.005f64.min(length / 2.0), 0.0]);
    let back = [0.0, 1.0, 0.0];
    // The pivot trails the tip by the tool's length; the start keeps the whole tool in
    // the scan's field of view (outside it counts as tissue).
    let j_max = ((volume.bounds().max[1] - tool_length_m - volume.position([0.0; 3])[1]) / spacing[1]).floor();
    let j_max = (j_max.max(first as f64) as usize).min(ny - 1);
    let start_j = (first..=j_max).find(|&j| volume.get(i, j, k) as f64 >= start_clearance_m).unwrap_or(j_max);
    let start = vec3::add(at(start_j), vec3::scale(back, tool_length_m));
    let mouth = vec3::add(entry, vec3::scale(back, tool_length_m));
    let pharynx = vec3::add(tip_deep, vec3::scale(back, tool_length_m));
    // Push toward the walls above, below, to one side of and behind the deepest point,
    // the first three that are within 5 cm (a tube that goes on is not a wall).
    let push_targets = [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]
        .iter()
        .filter_map(|&dir| {
            let wall = distance_to_tissue(volume, tip_deep, dir);
            (wall < 0.05).then(|| vec3::add(pharynx, vec3::scale(dir, wall + PUSH_BEYOND_M)))
        })
        .take(3)
        .collect();
    Ok(Route { start, mouth, pharynx, push_targets })
}

/// Distance from `p` along unit `dir` to the first tissue, metres (at most 10 cm).
/// The route as given, and variants of it that push where one gradient is not enough:
/// into the corners between consecutive push targets' walls (their offsets from the
/// pharynx point added), sideways and diagonally across the airway (left, right, and up
/// and down on both sides, each as far from the pharynx point as the longest push), and
/// deep and up or down into the posterior wall (the route's own direction, beyond the
/// pharynx point). Each with its name; nobody tuned the guidance to them.
pub fn variants(route: &Route) -> Vec<(String, Route)> {
    let centre = route.pharynx;
    let offsets: Vec<V3> = route.push_targets.iter().map(|t| vec3::sub(*t, centre)).collect();
    let reach = offsets.iter().map(|o| vec3::norm(*o)).fold(PUSH_BEYOND_M, f64::max);
    let with = |targets: Vec<V3>| Route { push_targets: targets, ..route.clone() };
    let at = |direction: V3| vec3::add(centre, vec3::scale(direction, reach / vec3::norm(direction)));
    let corners = (0..offsets.len())
        .map(|i| vec3::add(centre, vec3::add(offsets[i], offsets[(i + 1) % offsets.len()])))
        .collect::<Vec<_>>();
    let inward = vec3::sub(route.pharynx, route.start);
    let inward = vec3::scale(inward, 1.0 / vec3::norm(inward).max(1e-9));
    let mut out = vec![("given".to_string(), route.clone())];
    if offsets.len() >= 2 {
        out.push(("corners".into(), with(corners)));
    }
    out.push((
        "across".into(),
        with(vec![
            at([1.0, 0.0, 0.0]),
            at([1.0, 0.0, 1.0]),
            at([-1.0, 0.0, -1.0]),
            at([-1.0, 0.0, 0.0]),
            at([-1.0, 0.0, 1.0]),
        ]),
    ));
    out.push((
        "deep".into(),
        with(vec![at(inward), at(vec3::add(inward, [0.0, 0.0, 1.0])), at(vec3::add(inward, [0.0, 0.0, -1.0]))]),
    ));
    out
}

fn distance_to_tissue(volume: &SdfVolume, p: V3, dir: V3) -> f64 {
    let step = volume.voxel_size() / 2.0;
    let mut t = 0.0;
    while t < 0.1 {
        let q = volume.voxel_index(vec3::add(p, vec3::scale(dir, t)));
        let inside = (0..3).all(|a| q[a] >= 0.0 && q[a] <= (volume.dims[a] - 1) as f64);
        if !inside || volume.trilinear(q).0 <= 0.0 {
            return t;
        }
        t += step;
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;
    use ct_volume::mask::MaskSettings;
    use ct_volume::phantom::{head_phantom, is_reachable_air, PhantomSettings};

    #[test]
    fn on_the_phantom_the_route_enters_the_mouth_and_the_pushes_go_beyond_the_walls() {
        let volume = SdfVolume::from_scan(&head_phantom(&PhantomSettings::small()), &MaskSettings::default()).unwrap();
        let length = 0.04;
        let route = find_route(&volume, length, 0.004, 0.02).unwrap();
        // The pivot moves posteriorly (-y) from the start through the mouth.
        assert!(route.start[1] > route.mouth[1] && route.mouth[1] > route.pharynx[1], "{route:?}");
        // At the deepest point the tip is in the phantom's real airway.
        let tip = vec3::sub(route.pharynx, [0.0, length, 0.0]);
        assert!(is_reachable_air(tip), "tip {tip:?}");
        assert_eq!(route.push_targets.len(), 3);
        for target in &route.push_targets {
            let tip = vec3::sub(*target, [0.0, length, 0.0]);
            assert!(!is_reachable_air(tip), "push target {target:?} does not reach tissue");
        }
    }

    #[test]
    fn air_with_no_tissue_around_it_is_no_airway() {
        let scan = head_phantom(&PhantomSettings::tiny());
        let mut volume = SdfVolume::from_scan(&scan, &MaskSettings::default()).unwrap();
        // Close the mouth: everything anterior of the face's deepest point becomes tissue
        // except a layer of outside air.
        for d in volume.data.iter_mut() {
            *d = d.min(0.0);
        }
        let ny = volume.dims[1];
        for k in 0..volume.dims[2] {
            for i in 0..volume.dims[0] {
                let index = volume.index(i, ny - 1, k);
                volume.data[index] = 0.05;
            }
        }
        assert!(matches!(find_route(&volume, 0.04, 0.004, 0.0), Err(RouteError::NoOpenAirway { .. })));
    }
}
