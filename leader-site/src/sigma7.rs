//! The Force Dimension Sigma 7 through its SDK (`libdhd`, the `dhd` C API), loaded at
//! run time with `libloading`: the SDK is proprietary and
//! installed separately, so the program builds and runs without it and says clearly
//! when it is missing.
//!
//! The mapping from what the SDK returns (position in metres, the orientation frame as a
//! 3x3 rotation matrix, gripper angle, buttons) to a [`DeviceReading`] is plain Rust in
//! [`reading_from_sdk`], unit-tested without hardware. Buttons: which index is the
//! engage button, the clutch and the dead-man is configuration (foot pedals are wired
//! as extra buttons on the Sigma 7).

use nalgebra::{Matrix3, Rotation3, UnitQuaternion};

use crate::device::{DeviceError, DeviceReading};

/// Which SDK button index does what.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ButtonMap {
    pub engage: u8,
    pub clutch: u8,
    pub dead_man: u8,
}

impl Default for ButtonMap {
    fn default() -> Self {
        // The handle's user button engages; two foot pedals: clutch and dead-man.
        Self { engage: 0, clutch: 1, dead_man: 2 }
    }
}

/// The raw values one SDK poll returns.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SdkSample {
    pub position_m: [f64; 3],
    /// Row-major orientation frame (`dhdGetOrientationFrame`).
    pub frame: [[f64; 3]; 3],
    pub gripper_rad: f64,
    /// Bit `i` set: button `i` pressed (`dhdGetButtonMask`).
    pub buttons: u32,
}

/// Largest departure of the orientation frame from a rotation that is accepted.
const FRAME_TOLERANCE: f64 = 1e-3;

/// Turns one SDK poll into a reading, refusing values a working device cannot report.
pub fn reading_from_sdk(sample: &SdkSample, map: &ButtonMap) -> Result<DeviceReading, DeviceError> {
    let all = sample.position_m.iter().chain(sample.frame.iter().flatten()).chain(std::iter::once(&sample.gripper_rad));
    if !all.clone().all(|x| x.is_finite()) {
        return Err(DeviceError::BadReading("a non-finite position, frame or gripper angle".into()));
    }
    if sample.position_m.iter().any(|x| x.abs() > 1.0) {
        return Err(DeviceError::BadReading(format!(
            "position {:?} m is outside any haptic workspace",
            sample.position_m
        )));
    }
    let f = sample.frame;
    let m = Matrix3::new(f[0][0], f[0][1], f[0][2], f[1][0], f[1][1], f[1][2], f[2][0], f[2][1], f[2][2]);
    let orthogonality = (m.transpose() * m - Matrix3::identity()).abs().max();
    if orthogonality > FRAME_TOLERANCE || m.determinant() < 0.0 {
        return Err(DeviceError::BadReading(format!(
            "the orientation frame is not a rotation (error {orthogonality:.2e})"
        )));
    }
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m));
    let c = q.coords;
    let pressed = |i: u8| i < 32 && sample.buttons & (1 << i) != 0;
    Ok(DeviceReading {
        position: sample.position_m,
        orientation: [c.x, c.y, c.z, c.w],
        gripper_rad: sample.gripper_rad,
        engage_button: pressed(map.engage),
        clutch_pressed: pressed(map.clutch),
        dead_man: pressed(map.dead_man),
        finished: false,
    })
}

/// Opens the first Sigma 7 through the SDK at `library` (a file name the dynamic loader
/// finds, e.g. `libdhd.so`, or a path).
pub fn open(library: &str, map: ButtonMap) -> Result<sdk::Sigma7, DeviceError> {
    sdk::Sigma7::open(library, map)
}

pub mod sdk {
    //! The `dhd` C API, bound at run time. Every call is checked: the SDK returns a
    //! negative value on error and `dhdErrorGetLastStr` says why.

    use std::ffi::{c_char, c_int, CStr};
    use std::time::Instant;

    use super::{reading_from_sdk, ButtonMap, SdkSample};
    use crate::device::{DeviceError, DeviceReading, InputDevice, Wrench};

    type Open = unsafe extern "C" fn() -> c_int;
    type Close = unsafe extern "C" fn(c_char) -> c_int;
    type GetPosition = unsafe extern "C" fn(*mut f64, *mut f64, *mut f64, c_char) -> c_int;
    type GetOrientationFrame = unsafe extern "C" fn(*mut [f64; 3], c_char) -> c_int;
    type GetGripperAngleRad = unsafe extern "C" fn(*mut f64, c_char) -> c_int;
    type GetButtonMask = unsafe extern "C" fn(c_char) -> u32;
    type SetForceTorqueGripper = unsafe extern "C" fn(f64, f64, f64, f64, f64, f64, f64, c_char) -> c_int;
    type EnableForce = unsafe extern "C" fn(u8, c_char) -> c_int;
    type ErrorGetLastStr = unsafe extern "C" fn() -> *const c_char;
    type GetSystemName = unsafe extern "C" fn(c_char) -> *const c_char;
    type GetComFreq = unsafe extern "C" fn(c_char) -> f64;

    struct Api {
        close: Close,
        get_position: GetPosition,
        get_orientation_frame: GetOrientationFrame,
        get_gripper_angle_rad: GetGripperAngleRad,
        get_button_mask: GetButtonMask,
        set_force_torque_gripper: SetForceTorqueGripper,
        enable_force: EnableForce,
        error_get_last_str: ErrorGetLastStr,
        get_com_freq: GetComFreq,
    }

    /// An open Sigma 7.
    pub struct Sigma7 {
        api: Api,
        id: c_char,
        name: String,
        map: ButtonMap,
        // Kept last: the function pointers above live as long as the library.
        _library: libloading::Library,
    }

    fn symbol<T: Copy>(library: &libloading::Library, path: &str, name: &str) -> Result<T, DeviceError> {
        // SAFETY: the type given for each name is the dhd API's C signature.
        unsafe { library.get::<T>(name.as_bytes()) }.map(|s| *s).map_err(|e| {
            DeviceError::Unavailable(format!("{path} has no {name} (is it the Force Dimension SDK?): {e}"))
        })
    }

    impl Sigma7 {
        pub fn open(path: &str, map: ButtonMap) -> Result<Self, DeviceError> {
            // SAFETY: loading a library runs its initialisers; the SDK's are benign.
            let library = unsafe { libloading::Library::new(path) }.map_err(|e| {
                DeviceError::Unavailable(format!(
                    "the Force Dimension SDK is not installed or not found ({path}: {e}); install it and set \
                     device.sigma7.library, or use one of the other devices: scripted, replay:<file.mcap>"
                ))
            })?;
            let open: Open = symbol(&library, path, "dhdOpen")?;
            let get_system_name: GetSystemName = symbol(&library, path, "dhdGetSystemName")?;
            let api = Api {
                close: symbol(&library, path, "dhdClose")?,
                get_position: symbol(&library, path, "dhdGetPosition")?,
                get_orientation_frame: symbol(&library, path, "dhdGetOrientationFrame")?,
                get_gripper_angle_rad: symbol(&library, path, "dhdGetGripperAngleRad")?,
                get_button_mask: symbol(&library, path, "dhdGetButtonMask")?,
                set_force_torque_gripper: symbol(&library, path, "dhdSetForceAndTorqueAndGripperForce")?,
                enable_force: symbol(&library, path, "dhdEnableForce")?,
                error_get_last_str: symbol(&library, path, "dhdErrorGetLastStr")?,
                get_com_freq: symbol(&library, path, "dhdGetComFreq")?,
            };
            // SAFETY: plain C calls with no pointers.
            let id = unsafe { open() };
            if id < 0 {
                let why = last_error(&api);
                return Err(DeviceError::Unavailable(format!("no Force Dimension device could be opened: {why}")));
            }
            let id = id as c_char;
            // SAFETY: the SDK returns a static NUL-terminated string or null.
            let name = unsafe { c_string(get_system_name(id)) }.unwrap_or_else(|| "unknown".into());
            let device = Self { api, id, name, map, _library: library };
            // SAFETY: plain C call.
            if unsafe { (device.api.enable_force)(1, device.id) } < 0 {
                return Err(device.error("dhdEnableForce"));
            }
            Ok(device)
        }

        fn error(&self, call: &str) -> DeviceError {
            DeviceError::Lost(format!("{call} failed: {}", last_error(&self.api)))
        }

        /// The SDK's measured communication rate, Hz.
        pub fn com_rate_hz(&self) -> f64 {
            // SAFETY: plain C call.
            unsafe { (self.api.get_com_freq)(self.id) * 1000.0 }
        }
    }

    unsafe fn c_string(p: *const c_char) -> Option<String> {
        (!p.is_null()).then(|| unsafe { CStr::from_ptr(p) }.to_string_lossy().into_owned())
    }

    fn last_error(api: &Api) -> String {
        // SAFETY: the SDK returns a static NUL-terminated string or null.
        unsafe { c_string((api.error_get_last_str)()) }.unwrap_or_else(|| "unknown error".into())
    }

    impl InputDevice for Sigma7 {
        fn describe(&self) -> String {
            format!("Force Dimension {} (dhd id {})", self.name, self.id)
        }

        fn read(&mut self, _now: Instant) -> Result<DeviceReading, DeviceError> {
            let mut s = SdkSample { position_m: [0.0; 3], frame: [[0.0; 3]; 3], gripper_rad: 0.0, buttons: 0 };
            let [px, py, pz] = &mut s.position_m;
            // SAFETY: every pointer is to a live local of the type the API writes.
            unsafe {
                if (self.api.get_position)(px, py, pz, self.id) < 0 {
                    return Err(self.error("dhdGetPosition"));
                }
                if (self.api.get_orientation_frame)(s.frame.as_mut_ptr(), self.id) < 0 {
                    return Err(self.error("dhdGetOrientationFrame"));
                }
                if (self.api.get_gripper_angle_rad)(&mut s.gripper_rad, self.id) < 0 {
                    return Err(self.error("dhdGetGripperAngleRad"));
                }
                s.buttons = (self.api.get_button_mask)(self.id);
            }
            reading_from_sdk(&s, &self.map)
        }

        fn render(&mut self, w: &Wrench) -> Result<(), DeviceError> {
            let [fx, fy, fz] = w.force_n;
            let [tx, ty, tz] = w.torque_nm;
            // SAFETY: plain C call. A positive return is DHD_MOTOR_SATURATED, not an error.
            if unsafe { (self.api.set_force_torque_gripper)(fx, fy, fz, tx, ty, tz, 0.0, self.id) } < 0 {
                return Err(self.error("dhdSetForceAndTorqueAndGripperForce"));
            }
            Ok(())
        }
    }

    impl Drop for Sigma7 {
        fn drop(&mut self) {
            // SAFETY: plain C calls; zero force before letting go of the device.
            unsafe {
                (self.api.set_force_torque_gripper)(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, self.id);
                (self.api.close)(self.id);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> SdkSample {
        // 90 degrees about z.
        SdkSample {
            position_m: [0.01, -0.02, 0.03],
            frame: [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
            gripper_rad: 0.3,
            buttons: 0b101,
        }
    }

    #[test]
    fn sdk_values_map_to_a_reading_with_the_configured_buttons() {
        let r = reading_from_sdk(&sample(), &ButtonMap::default()).unwrap();
        assert_eq!(r.position, [0.01, -0.02, 0.03]);
        let q = r.orientation();
        let expected = UnitQuaternion::from_axis_angle(&nalgebra::Vector3::z_axis(), std::f64::consts::FRAC_PI_2);
        assert!(q.angle_to(&expected) < 1e-12);
        assert!(r.engage_button && !r.clutch_pressed && r.dead_man);
        let swapped = reading_from_sdk(&sample(), &ButtonMap { engage: 1, clutch: 0, dead_man: 2 }).unwrap();
        assert!(!swapped.engage_button && swapped.clutch_pressed);
    }

    #[test]
    fn impossible_sdk_values_are_refused() {
        let mut s = sample();
        s.position_m[1] = f64::NAN;
        assert!(reading_from_sdk(&s, &ButtonMap::default()).is_err());
        let mut s = sample();
        s.frame[0][0] = 0.5;
        let err = reading_from_sdk(&s, &ButtonMap::default()).unwrap_err();
        assert!(err.to_string().contains("not a rotation"), "{err}");
        let mut s = sample();
        s.frame[2][2] = -1.0;
        assert!(reading_from_sdk(&s, &ButtonMap::default()).is_err(), "a reflection is not a rotation");
        let mut s = sample();
        s.position_m[0] = 3.0;
        assert!(reading_from_sdk(&s, &ButtonMap::default()).is_err());
    }

    #[test]
    fn a_missing_sdk_is_a_clear_error_naming_the_other_devices() {
        let err = open("/nonexistent/libdhd.so", ButtonMap::default()).err().unwrap().to_string();
        assert!(err.contains("not installed") && err.contains("scripted"), "{err}");
    }
}
