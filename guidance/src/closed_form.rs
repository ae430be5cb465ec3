//! The point model's exact solution for one constraint and no active speed limit:
//! the damped command projected onto the feasible half-space. The solver must agree
//! with it (tests), and it documents what the QP does in the simplest case.

use crate::vec3::{self, V3};

/// `argmin |v - v_des|^2 + lambda |v|^2  s.t.  -g . v <= eta (d - d_safe)`.
///
/// Completing the square, the cost is `(1 + lambda) |v - v_des / (1 + lambda)|^2` plus a
/// constant, so the answer is the Euclidean projection of `v_des / (1 + lambda)` onto
/// the half-space `a . v <= b` with `a = -g`, `b = eta (d - d_safe)`.
pub fn point_projection(v_des: V3, lambda: f64, g: V3, d: f64, d_safe: f64, eta: f64) -> V3 {
    let free = vec3::scale(v_des, 1.0 / (1.0 + lambda));
    let a = vec3::scale(g, -1.0);
    let b = eta * (d - d_safe);
    let excess = vec3::dot(a, free) - b;
    let aa = vec3::dot(a, a);
    if excess <= 0.0 || aa == 0.0 {
        return free;
    }
    vec3::sub(free, vec3::scale(a, excess / aa))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_safe_command_is_only_damped_and_an_unsafe_one_is_stopped_at_the_allowed_rate() {
        // Tissue below (gradient +z), 20 mm away, d_safe 10 mm, eta 5: may approach at 5 cm/s.
        let g = [0.0, 0.0, 1.0];
        let away = point_projection([0.0, 0.01, 0.02], 0.0, g, 0.02, 0.01, 5.0);
        assert_eq!(away, [0.0, 0.01, 0.02]);
        let towards = point_projection([0.01, 0.0, -0.2], 0.0, g, 0.02, 0.01, 5.0);
        assert!((towards[2] + 0.05).abs() < 1e-12 && (towards[0] - 0.01).abs() < 1e-12, "{towards:?}");
        let damped = point_projection([0.1, 0.0, 0.0], 1.0, g, 0.02, 0.01, 5.0);
        assert_eq!(damped, [0.05, 0.0, 0.0]);
    }
}
