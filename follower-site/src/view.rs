//! The session as Foxglove shows it: the scene's messages, built from the core's
//! snapshots with the Foxglove SDK's own schema types (`foxglove` 0.30, its protobuf
//! `foxglove.*` messages, so the schemas a file or a live client gets are Foxglove's
//! published ones, never strings of ours), and the live view that serves them.
//!
//! Pure builders (a snapshot in, a message out). The live view is `site_view`'s
//! server, shared with the leader: the Foxglove WebSocket server on the session's
//! context, read only, on the SDK's own tokio runtime and fed by the recorder on the
//! service's shell thread, so a client never touches the control thread's timing.
//!
//! Frames: `base` (the arm's), `flange` (from `/tf`), `patient` (the scan's, from the
//! registration on `/tf`).

use follower_core::follower::Snapshot;
use follower_core::kinematics::joint_origins;
use foxglove::schemas::{
    ArrowPrimitive, Color, CylinderPrimitive, Duration, FrameTransform, LinePrimitive, Point3, Pose, Quaternion,
    SceneEntity, SceneUpdate, SpherePrimitive, TriangleListPrimitive, Vector3,
};
use neural_field::mesh::WallMesh;
use proto::geometry::Pose as WirePose;
use proto::messages::Mode;
use site_view::timestamp;

fn vector(p: [f64; 3]) -> Vector3 {
    Vector3 { x: p[0], y: p[1], z: p[2] }
}

fn point(p: [f64; 3]) -> Point3 {
    Point3 { x: p[0], y: p[1], z: p[2] }
}

fn identity() -> Quaternion {
    Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 1.0 }
}

fn at(p: [f64; 3], orientation: Quaternion) -> Option<Pose> {
    Some(Pose { position: Some(vector(p)), orientation: Some(orientation) })
}

fn rgba(r: f64, g: f64, b: f64, a: f64) -> Option<Color> {
    Some(Color { r, g, b, a })
}

/// `parent -> child` as a transform.
pub fn transform(ns: u64, parent: &str, child: &str, pose: &WirePose) -> FrameTransform {
    let p = site_view::pose(pose);
    FrameTransform {
        timestamp: Some(timestamp(ns)),
        parent_frame_id: parent.into(),
        child_frame_id: child.into(),
        translation: p.position,
        rotation: p.orientation,
    }
}

fn entity(ns: u64, frame: &str, id: &str) -> SceneEntity {
    SceneEntity {
        timestamp: Some(timestamp(ns)),
        frame_id: frame.into(),
        id: id.into(),
        // Zero: shown until replaced.
        lifetime: Some(Duration::new(0, 0)),
        ..Default::default()
    }
}

/// The mode's colour: green while following freely, orange while guidance corrects,
/// red while recovering, grey while holding.
pub fn mode_color(mode: &Mode) -> Option<Color> {
    match mode {
        Mode::Engaged => rgba(0.2, 0.8, 0.3, 1.0),
        Mode::Guided { .. } => rgba(1.0, 0.55, 0.0, 1.0),
        Mode::Recovering { .. } => rgba(0.9, 0.1, 0.1, 1.0),
        _ => rgba(0.6, 0.6, 0.6, 1.0),
    }
}

/// The tool as a cylinder on the flange in the mode's colour, the binding constraints
/// as red arrows along the field's gradient at their samples, and each sample's
/// clearance as a sphere coloured against `d_safe_m` (`patient`; empty entities while
/// holding, which clear the last ones).
pub fn tool_scene(ns: u64, snapshot: &Snapshot, tool_length_m: f64, tool_radius_m: f64, d_safe_m: f64) -> SceneUpdate {
    let d = tool_radius_m * 2.0;
    let mut tool = entity(ns, "flange", "tool");
    tool.frame_locked = true;
    // Foxglove cylinders are centred on their pose and run along z: the tool runs from
    // the flange along its +z.
    tool.cylinders.push(CylinderPrimitive {
        pose: at([0.0, 0.0, tool_length_m / 2.0], identity()),
        size: Some(vector([d, d, tool_length_m])),
        bottom_scale: 1.0,
        top_scale: 1.0,
        color: mode_color(&snapshot.mode),
    });
    let mut constraints = entity(ns, "patient", "constraints");
    let c = &snapshot.constraints;
    for (p, g) in c.points.iter().zip(&c.gradients).take(c.count) {
        // Foxglove arrows point along their pose's +x.
        let q = nalgebra::UnitQuaternion::rotation_between(&nalgebra::Vector3::x(), &nalgebra::Vector3::from(*g))
            .unwrap_or_else(|| {
                nalgebra::UnitQuaternion::from_axis_angle(&nalgebra::Vector3::z_axis(), std::f64::consts::PI)
            });
        let q = q.coords;
        constraints.arrows.push(ArrowPrimitive {
            pose: at(*p, Quaternion { x: q.x, y: q.y, z: q.z, w: q.w }),
            shaft_length: 0.008,
            shaft_diameter: 0.0008,
            head_length: 0.003,
            head_diameter: 0.002,
            color: rgba(0.9, 0.1, 0.1, 1.0),
        });
    }
    // Each sample's clearance: a sphere on the tool's axis, green at `d_safe` and beyond,
    // through orange to red at the wall.
    let mut clearances = entity(ns, "patient", "sample_clearance");
    for (p, d) in snapshot.samples.iter() {
        clearances.spheres.push(SpherePrimitive {
            pose: at(p.map(f64::from), identity()),
            size: Some(vector([tool_radius_m * 2.4; 3])),
            color: clearance_color(f64::from(*d), d_safe_m),
        });
    }
    SceneUpdate { deletions: Vec::new(), entities: vec![tool, constraints, clearances] }
}

/// A sample's colour for its clearance: green at `d_safe` and beyond, through orange,
/// red at the wall and in tissue.
pub fn clearance_color(distance_m: f64, d_safe_m: f64) -> Option<Color> {
    let share = (distance_m / d_safe_m.max(1e-6)).clamp(0.0, 1.0);
    rgba(1.0 - 0.8 * share, 0.2 + 0.6 * share, 0.2, 0.9)
}

/// The UR5e as a kinematic skeleton from its DH model: a line through its joints'
/// frames, base to flange, and a sphere at each joint (`base`).
pub fn arm_scene(ns: u64, snapshot: &Snapshot) -> SceneUpdate {
    let origins = joint_origins(&snapshot.joints);
    let mut arm = entity(ns, "base", "ur5e");
    arm.lines.push(LinePrimitive {
        r#type: foxglove::schemas::line_primitive::Type::LineStrip as i32,
        pose: at([0.0; 3], identity()),
        thickness: 0.02,
        scale_invariant: false,
        points: origins.iter().copied().map(point).collect(),
        color: rgba(0.35, 0.55, 0.8, 0.9),
        ..Default::default()
    });
    for o in origins {
        arm.spheres.push(SpherePrimitive {
            pose: at(o, identity()),
            size: Some(vector([0.035; 3])),
            color: rgba(0.2, 0.3, 0.45, 1.0),
        });
    }
    SceneUpdate { deletions: Vec::new(), entities: vec![arm] }
}

/// What the view shows of a field: its wall, and where configured its `d_safe` shell
/// (the level set at `d_safe`, metres, which the tool's surface must stay outside).
#[derive(Debug, Clone)]
pub struct Airway {
    pub wall: WallMesh,
    pub d_safe_shell: Option<(f64, WallMesh)>,
}

fn mesh_entity(ns: u64, id: &str, field: &str, mesh: &WallMesh, color: Option<Color>) -> SceneEntity {
    let mut shown = entity(ns, "patient", id);
    shown.metadata.push(foxglove::schemas::KeyValuePair { key: "field".into(), value: field.into() });
    shown.triangles.push(TriangleListPrimitive {
        pose: at([0.0; 3], identity()),
        points: mesh.vertices.iter().map(|v| point(v.map(f64::from))).collect(),
        color,
        colors: Vec::new(),
        indices: mesh.triangles.iter().flatten().copied().collect(),
    });
    shown
}

/// The field's wall as a translucent mesh in `patient`, named for its version, and the
/// `d_safe` shell in faint blue where there is one.
pub fn airway_scene(ns: u64, field: &str, airway: &Airway) -> SceneUpdate {
    let mut entities = vec![mesh_entity(ns, "airway", field, &airway.wall, rgba(0.85, 0.45, 0.45, 0.35))];
    if let Some((d_safe_m, shell)) = &airway.d_safe_shell {
        let mut entity = mesh_entity(ns, "d_safe", field, shell, rgba(0.3, 0.6, 1.0, 0.15));
        entity.metadata.push(foxglove::schemas::KeyValuePair { key: "d_safe_m".into(), value: d_safe_m.to_string() });
        entities.push(entity);
    }
    SceneUpdate { deletions: Vec::new(), entities }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn triangle() -> WallMesh {
        WallMesh {
            vertices: vec![[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.01, 0.0]],
            triangles: vec![[0, 1, 2]],
            grid_step_m: 0.002,
            cluster_m: 0.0,
        }
    }

    #[test]
    fn a_sample_is_green_at_d_safe_and_red_at_the_wall() {
        let green = clearance_color(0.006, 0.005).unwrap();
        let red = clearance_color(-0.001, 0.005).unwrap();
        let between = clearance_color(0.0025, 0.005).unwrap();
        assert!(green.g > green.r && red.r > red.g, "{green:?} {red:?}");
        assert!(between.r > green.r && between.r < red.r, "{between:?}");
    }

    #[test]
    fn the_airway_shows_its_wall_and_the_d_safe_shell_only_when_asked() {
        let alone = airway_scene(7, "p/f/v1", &Airway { wall: triangle(), d_safe_shell: None });
        assert_eq!(alone.entities.iter().map(|e| e.id.as_str()).collect::<Vec<_>>(), ["airway"]);
        let both = airway_scene(7, "p/f/v1", &Airway { wall: triangle(), d_safe_shell: Some((0.005, triangle())) });
        assert_eq!(both.entities.iter().map(|e| e.id.as_str()).collect::<Vec<_>>(), ["airway", "d_safe"]);
        for e in &both.entities {
            assert_eq!(e.frame_id, "patient");
            let mesh = &e.triangles[0];
            assert_eq!((mesh.points.len(), mesh.indices.as_slice()), (3, &[0u32, 1, 2][..]));
        }
        assert!(both.entities[1].metadata.iter().any(|kv| kv.key == "d_safe_m" && kv.value == "0.005"));
    }
}
