//! The Sigma 7 binding against a stand-in `libdhd` built here from
//! `tests/fake-dhd/fake_dhd.c` with the system C compiler: the same C ABI the Force
//! Dimension SDK exports, so the run-time loading, every call's signature, the mapping
//! of the SDK's values and the error paths are exercised without the proprietary SDK.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use leader_site::device::{InputDevice, Wrench};
use leader_site::sigma7::{self, ButtonMap};

fn build_fake(dir: &Path) -> PathBuf {
    let source = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fake-dhd/fake_dhd.c");
    let library = dir.join("libdhd-fake.so");
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    let out = Command::new(&cc)
        .args(["-shared", "-fPIC", "-O1", "-o"])
        .arg(&library)
        .arg(&source)
        .output()
        .unwrap_or_else(|e| panic!("this test needs a C compiler ({cc}): {e}"));
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    library
}

#[test]
fn the_sdk_is_loaded_at_run_time_read_mapped_and_given_forces() {
    let dir = tempfile::tempdir().unwrap();
    let library = build_fake(dir.path());
    let mut device = sigma7::open(library.to_str().unwrap(), ButtonMap::default()).unwrap();
    assert!(device.describe().contains("sigma.7 (stand-in)"), "{}", device.describe());
    assert_eq!(device.com_rate_hz(), 4000.0);
    let reading = device.read(Instant::now()).unwrap();
    assert_eq!(reading.position, [0.01, -0.02, 0.03]);
    let turn = reading.orientation().angle();
    assert!((turn - std::f64::consts::FRAC_PI_2).abs() < 1e-12, "{turn}");
    assert_eq!(reading.gripper_rad, 0.25);
    // Mask 0b101: button 0 (engage) and button 2 (dead-man); the clutch pedal is up.
    assert!(reading.engage_button && reading.dead_man && !reading.clutch_pressed);

    device.render(&Wrench { force_n: [1.0, -2.0, 3.0], torque_nm: [0.1, 0.0, -0.1] }).unwrap();
    // The test's own handle keeps the library (and its state) loaded after the device
    // lets go of it.
    // SAFETY: the stand-in library's test hook, with its C signature.
    let lib = unsafe { libloading::Library::new(&library) }.unwrap();
    let last_force = || unsafe {
        let hook: libloading::Symbol<unsafe extern "C" fn(*mut [f64; 7])> = lib.get(b"fakeLastForce").unwrap();
        let mut out = [f64::NAN; 7];
        hook(&mut out);
        out
    };
    assert_eq!(last_force(), [1.0, -2.0, 3.0, 0.1, 0.0, -0.1, 0.0]);
    drop(device);
    let after_close = last_force();
    assert_eq!(after_close, [0.0; 7], "closing the device zeroes its force first");
}

#[test]
fn a_library_that_is_not_the_sdk_and_a_missing_device_are_clear_errors() {
    let libc = ["/lib/x86_64-linux-gnu/libm.so.6", "/usr/lib/x86_64-linux-gnu/libm.so.6", "/lib64/libm.so.6"]
        .into_iter()
        .find(|p| Path::new(p).exists());
    if let Some(path) = libc {
        let err = sigma7::open(path, ButtonMap::default()).err().unwrap().to_string();
        assert!(err.contains("dhdOpen") && err.contains("Force Dimension SDK"), "{err}");
    }
    let dir = tempfile::tempdir().unwrap();
    let library = build_fake(dir.path());
    let out = Command::new(std::env::current_exe().unwrap())
        // The name alone: in the integration executable it sits under its module.
        .args(["no_device_child", "--nocapture", "--ignored"])
        .env("FAKE_DHD_NO_DEVICE", "1")
        .env("FAKE_DHD_PATH", &library)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success() && text.contains("1 passed"), "{text}");
}

/// Run by the test above in a child process, where the stand-in has no device.
#[test]
#[ignore = "run as a child of a_library_that_is_not_the_sdk_and_a_missing_device_are_clear_errors"]
fn no_device_child() {
    let path = std::env::var("FAKE_DHD_PATH").unwrap();
    let err = sigma7::open(&path, ButtonMap::default()).err().unwrap().to_string();
    assert!(err.contains("no Force Dimension device") && err.contains("no device found"), "{err}");
}
