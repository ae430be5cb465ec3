/* A stand-in for the Force Dimension SDK (libdhd) with the same C ABI, for testing the
 * leader's run-time binding without the proprietary SDK or a device. It reports a
 * fixed pose that the test can change, and remembers the last force it was asked to
 * render. FAKE_DHD_NO_DEVICE=1 makes dhdOpen fail the way the SDK does without a
 * device. */
#include <stdlib.h>
#include <string.h>

static double position[3] = {0.01, -0.02, 0.03};
static double frame[3][3] = {{0.0, -1.0, 0.0}, {1.0, 0.0, 0.0}, {0.0, 0.0, 1.0}};
static double gripper = 0.25;
static unsigned int buttons = 0x5;
static double last_force[7];
static int forces_enabled = 0;
static int opened = 0;
static const char *last_error = "no error";

int dhdOpen(void) {
    if (getenv("FAKE_DHD_NO_DEVICE")) {
        last_error = "no device found";
        return -1;
    }
    opened = 1;
    return 0;
}
int dhdClose(char id) { (void)id; opened = 0; return 0; }
const char *dhdGetSystemName(char id) { (void)id; return "sigma.7 (stand-in)"; }
const char *dhdErrorGetLastStr(void) { return last_error; }
double dhdGetComFreq(char id) { (void)id; return 4.0; }
int dhdEnableForce(unsigned char on, char id) { (void)id; forces_enabled = on; return 0; }
int dhdGetPosition(double *x, double *y, double *z, char id) {
    (void)id;
    if (!opened) { last_error = "device not open"; return -1; }
    *x = position[0]; *y = position[1]; *z = position[2];
    return 0;
}
int dhdGetOrientationFrame(double m[3][3], char id) {
    (void)id;
    memcpy(m, frame, sizeof frame);
    return 0;
}
int dhdGetGripperAngleRad(double *a, char id) { (void)id; *a = gripper; return 0; }
unsigned int dhdGetButtonMask(char id) { (void)id; return buttons; }
int dhdSetForceAndTorqueAndGripperForce(double fx, double fy, double fz, double tx, double ty, double tz, double fg, char id) {
    (void)id;
    double f[7] = {fx, fy, fz, tx, ty, tz, fg};
    memcpy(last_force, f, sizeof f);
    return forces_enabled ? 0 : -1;
}

/* Test hooks, not part of the SDK. */
void fakeSetPosition(double x, double y, double z) { position[0] = x; position[1] = y; position[2] = z; }
void fakeLastForce(double out[7]) { memcpy(out, last_force, sizeof last_force); }
