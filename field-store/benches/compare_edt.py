"""Times the Python `edt` package and scipy on the mask written by benches/edt.rs, each
in a child process so peak memory (ru_maxrss) is its own, and compares values with
ours. Usage: compare_edt.py DIR "sz,sy,sx"."""
import json
import subprocess
import sys

CHILD = r"""
import json, resource, sys, time
import numpy as np
method, directory, aniso = sys.argv[1], sys.argv[2], tuple(float(v) for v in sys.argv[3].split(","))
mask = np.load(directory + "/mask.npy")
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
start = time.perf_counter()
if method == "edt":
    import edt
    d = edt.sdf(mask, anisotropy=aniso, parallel=2)
else:
    from scipy import ndimage
    d = ndimage.distance_transform_edt(mask, sampling=aniso)
seconds = time.perf_counter() - start
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
out = {"seconds": seconds, "peak_mib": peak / 1024, "delta_mib": (peak - base) / 1024}
if method == "edt":
    ours = np.load(directory + "/ours.npy")
    out["max_abs_diff_mm"] = float(np.max(np.abs(ours.astype(np.float64) - d.astype(np.float64))))
    out["identical"] = bool(np.array_equal(ours, d.astype(np.float32)))
print(json.dumps(out))
"""

directory, aniso = sys.argv[1], sys.argv[2]
for method in ["edt", "scipy"]:
    result = subprocess.run([sys.executable, "-c", CHILD, method, directory, aniso], capture_output=True, text=True)
    if result.returncode != 0:
        print(f"{method}: failed: {result.stderr.strip()[-300:]}")
        continue
    r = json.loads(result.stdout)
    line = f"{method}: {r['seconds']:.3f} s, peak RSS {r['peak_mib']:.0f} MiB (+{r['delta_mib']:.0f} MiB for the transform)"
    if "identical" in r:
        line += f"; ours vs edt.sdf: identical={r['identical']}, max |diff| {r['max_abs_diff_mm']:.2e} mm"
    print(line)
