//! The leader side of the cross-process tests: a `leader.toml` for the scripted
//! operator driving robot `ur5e-1` on the phantom's field, a client of `router`.

use std::path::{Path, PathBuf};

/// Writes `dir/leader.toml`. `scripted` is the body of `[device.scripted]` (the route
/// and timing); `retry_s` is how often the automatic operator asks to engage again.
pub fn write_leader_config(dir: &Path, router: &str, scripted: &str, retry_s: f64) -> PathBuf {
    let text = format!(
        r#"robot_id = "ur5e-1"
[zenoh]
mode = "client"
connect = ["{router}"]
[field]
patient_id = "phantom"
field_id = "airway"
version = 1
[device]
rate_hz = 500
[device.scripted]
{scripted}
[device.automatic]
lead_in_s = 0.2
retry_s = {retry_s}
[teleop]
scaling = 1.0
[link]
lost_after_ms = 400
[recording]
dir = "leader-recordings"
"#
    );
    let path = dir.join("leader.toml");
    std::fs::write(&path, text).unwrap();
    path
}
