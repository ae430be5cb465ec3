//! The operator's status line, pure: follower mode, clearance, loaded field (and a
//! newer one waiting to be switched in), link latency and loss, and the force being
//! rendered; or, when the link is lost, that and what it means. The shell prints it a
//! few times a second.

use proto::messages::Mode;

use crate::device::Wrench;
use crate::leader::FollowerView;
use crate::link::LinkView;

pub fn status_line(
    robot_id: &str,
    follower: Option<&FollowerView>,
    link: &LinkView,
    refusal: Option<&str>,
    wrench: &Wrench,
) -> String {
    if !link.up {
        let why = match link.silent_for {
            None => "no follower heard yet, connecting".to_owned(),
            Some(s) => format!(
                "no follower state for {:.1} s; the follower holds, engage again when it is back",
                s.as_secs_f64()
            ),
        };
        return format!("{robot_id}  LINK LOST: {why}");
    }
    let Some(f) = follower else { return format!("{robot_id}  waiting for the follower's state") };
    let mode = match &f.mode {
        Mode::Hold { reason } => format!("HOLD ({reason:?})"),
        Mode::Engaged => "ENGAGED".to_owned(),
        Mode::Guided { active_constraints } => format!("GUIDED ({active_constraints} active)"),
        Mode::Recovering { inside_margin } => {
            format!("RECOVERING ({inside_margin} inside the margin: steer away from the wall)")
        }
        Mode::Fault { reason } => format!("FAULT ({reason})"),
    };
    let clearance = f.min_clearance_m.map_or("clearance -".to_owned(), |c| format!("clearance {:.2} mm", c * 1e3));
    let mut field = f.field.as_ref().map_or("no field".to_owned(), |r| format!("field {r}"));
    if let Some(waiting) = &f.field_waiting {
        field.push_str(&format!(" ({waiting} verified, waiting: disengage to switch)"));
    }
    if let Some(refused) = &f.field_refused {
        field.push_str(&format!(" ({} REFUSED by the follower: {})", refused.field, refused.reason));
    }
    let rtt = link.rtt_s.map_or("rtt -".to_owned(), |r| format!("rtt {:.1} ms", r * 1e3));
    let force = nalgebra::Vector3::from(wrench.force_n).norm();
    let mut line =
        format!("{robot_id}  {mode}  {clearance}  {field}  {rtt}  loss {:.1} %  force {force:.2} N", link.loss * 100.0);
    if let Some(refusal) = refusal {
        line.push_str(&format!("  refused: {refusal}"));
    }
    line
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::teleop::Target;
    use std::time::Duration;

    #[test]
    fn the_line_shows_mode_clearance_field_and_link_or_that_the_link_is_lost() {
        let view = FollowerView {
            mode: Mode::Guided { active_constraints: 2 },
            min_clearance_m: Some(0.00421),
            field: Some(proto::messages::FieldRef { patient_id: "p1".into(), field_id: "airway".into(), version: 3 }),
            field_waiting: None,
            field_refused: None,
            actual: Target { position: nalgebra::Vector3::zeros(), orientation: nalgebra::UnitQuaternion::identity() },
        };
        let up = LinkView { rtt_s: Some(0.0013), loss: 0.05, up: true, silent_for: Some(Duration::from_millis(5)) };
        let w = Wrench { force_n: [0.0, 3.0, 4.0], torque_nm: [0.0; 3] };
        let line = status_line("ur5e-1", Some(&view), &up, None, &w);
        for part in
            ["GUIDED (2 active)", "clearance 4.21 mm", "field p1/airway/v3", "rtt 1.3 ms", "loss 5.0 %", "force 5.00 N"]
        {
            assert!(line.contains(part), "{part} missing from {line}");
        }
        let recovering = FollowerView { mode: Mode::Recovering { inside_margin: 3 }, ..view.clone() };
        let line = status_line("ur5e-1", Some(&recovering), &up, None, &w);
        assert!(line.contains("RECOVERING (3 inside the margin"), "{line}");
        let newer = proto::messages::FieldRef { patient_id: "p1".into(), field_id: "airway".into(), version: 4 };
        let waiting = FollowerView { field_waiting: Some(newer), ..view.clone() };
        let line = status_line("ur5e-1", Some(&waiting), &up, None, &w);
        assert!(line.contains("field p1/airway/v3 (p1/airway/v4 verified, waiting: disengage to switch)"), "{line}");
        let refused = proto::messages::FieldRefusal {
            field: proto::messages::FieldRef { patient_id: "p1".into(), field_id: "airway".into(), version: 5 },
            reason: "certified error 3.1 mm is too large for d_safe 5 mm".into(),
        };
        let told = FollowerView { field_refused: Some(refused), ..view.clone() };
        let line = status_line("ur5e-1", Some(&told), &up, None, &w);
        assert!(
            line.contains("field p1/airway/v3 (p1/airway/v5 REFUSED by the follower: certified error 3.1 mm"),
            "{line}"
        );
        let lost = LinkView { rtt_s: None, loss: 1.0, up: false, silent_for: Some(Duration::from_millis(1200)) };
        let line = status_line("ur5e-1", Some(&view), &lost, None, &Wrench::default());
        assert!(line.contains("LINK LOST") && line.contains("1.2 s"), "{line}");
    }
}
