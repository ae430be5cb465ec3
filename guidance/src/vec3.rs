//! The few 3-vector and rotation operations guidance needs, on plain arrays (the QP is
//! 6 variables; a linear-algebra crate would add nothing but conversions).

pub type V3 = [f64; 3];

#[inline]
pub fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

#[inline]
pub fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline]
pub fn scale(a: V3, s: f64) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}

#[inline]
pub fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Two unit vectors orthogonal to the unit vector `n` and to each other.
#[inline]
pub fn orthonormal_pair(n: V3) -> (V3, V3) {
    // Start from the axis least aligned with n.
    let axis = if n[0].abs() <= n[1].abs() && n[0].abs() <= n[2].abs() {
        [1.0, 0.0, 0.0]
    } else if n[1].abs() <= n[2].abs() {
        [0.0, 1.0, 0.0]
    } else {
        [0.0, 0.0, 1.0]
    };
    let t1 = cross(n, axis);
    let t1 = scale(t1, 1.0 / norm(t1));
    (t1, cross(n, t1))
}

#[inline]
pub fn cross(a: V3, b: V3) -> V3 {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

#[inline]
pub fn norm(a: V3) -> f64 {
    dot(a, a).sqrt()
}

/// Unit Hamilton quaternion `[x, y, z, w]`.
pub type Quat = [f64; 4];

/// Rotates `v` by the unit quaternion `q`.
#[inline]
pub fn rotate(q: Quat, v: V3) -> V3 {
    let u = [q[0], q[1], q[2]];
    let w = q[3];
    // v + 2 w (u x v) + 2 u x (u x v)
    let t = scale(cross(u, v), 2.0);
    add(add(v, scale(t, w)), cross(u, t))
}

/// Hamilton product `a * b`.
#[inline]
pub fn mul(a: Quat, b: Quat) -> Quat {
    let [ax, ay, az, aw] = a;
    let [bx, by, bz, bw] = b;
    [
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ]
}

#[inline]
pub fn conjugate(q: Quat) -> Quat {
    [-q[0], -q[1], -q[2], q[3]]
}

/// Rotation vector (axis times angle, radians, angle in [0, pi]) of a unit quaternion.
pub fn rotation_vector(q: Quat) -> V3 {
    // The shorter of the two equivalent rotations.
    let q = if q[3] < 0.0 { [-q[0], -q[1], -q[2], -q[3]] } else { q };
    let s = norm([q[0], q[1], q[2]]);
    if s < 1e-12 {
        return scale([q[0], q[1], q[2]], 2.0);
    }
    let angle = 2.0 * s.atan2(q[3]);
    scale([q[0], q[1], q[2]], angle / s)
}

/// Unit quaternion of a rotation vector.
pub fn from_rotation_vector(r: V3) -> Quat {
    let angle = norm(r);
    if angle < 1e-12 {
        return [r[0] / 2.0, r[1] / 2.0, r[2] / 2.0, 1.0];
    }
    let s = (angle / 2.0).sin() / angle;
    [r[0] * s, r[1] * s, r[2] * s, (angle / 2.0).cos()]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_vectors_round_trip_and_rotate_like_the_axis_angle() {
        let r = [0.3, -0.2, 0.5];
        let q = from_rotation_vector(r);
        let back = rotation_vector(q);
        assert!(norm(sub(back, r)) < 1e-12);
        // A quarter turn about z takes x to y.
        let q = from_rotation_vector([0.0, 0.0, std::f64::consts::FRAC_PI_2]);
        assert!(norm(sub(rotate(q, [1.0, 0.0, 0.0]), [0.0, 1.0, 0.0])) < 1e-12);
        let both = mul(q, q);
        assert!(norm(sub(rotate(both, [1.0, 0.0, 0.0]), [-1.0, 0.0, 0.0])) < 1e-12);
        assert!(norm(sub(rotate(mul(conjugate(q), q), [0.2, 0.3, 0.4]), [0.2, 0.3, 0.4])) < 1e-12);
    }
}
