// Takes a picture of a Telefield live view as it runs: Foxglove's reference client
// (@foxglove/ws-protocol over `ws`) subscribes to the follower's scene topics, decodes
// them with the schemas the server advertised (protobufjs), puts every entity into the
// patient frame through /tf, and a page with three.js draws them in Debian's headless
// Chromium, which writes the PNG. Two views: the whole scene (the UR5e's skeleton, the
// tool, the airway wall) and a close-up at the tool cut at the sagittal plane through
// its tip, with the tip's path as commanded (blue), corrected (orange) and followed
// (green) over the watched seconds, the binding constraints as red arrows and each
// sample's clearance as a sphere (green at d_safe, red at the wall).
//
// The Foxglove app is what people watch the live view with; it does not run offline,
// so this draws the same messages (the same topics, frames and colours the app's 3D
// panel uses) for the README's picture and for the viewer test. It prints one JSON
// object of what it drew and exits 1 if the airway, the tool or the arm never came,
// or the page did not draw them.
//
//   node deploy/foxglove/snapshot-live-view.mjs ws://127.0.0.1:PORT OUT.png \
//       [--watch-s 8] [--seconds 90] [--chromium chromium]
import http from "node:http";
import fs from "node:fs";
import path from "node:path";
import os from "node:os";
import { execFile } from "node:child_process";
import { fileURLToPath } from "node:url";
import { connect, decoderFor } from "./live-client.mjs";
const here = path.dirname(fileURLToPath(import.meta.url));

const args = process.argv.slice(2);
const [url, out] = args;
let watchS = 8;
let seconds = 90;
let chromium = "chromium";
for (let i = 2; i < args.length; i += 2) {
  if (args[i] === "--watch-s") watchS = Number(args[i + 1]);
  else if (args[i] === "--seconds") seconds = Number(args[i + 1]);
  else if (args[i] === "--chromium") chromium = args[i + 1];
  else throw new Error(`unknown argument ${args[i]}`);
}
if (!url || !out) throw new Error("usage: snapshot-live-view.mjs ws://HOST:PORT OUT.png [--watch-s S] [--seconds S]");

// --- rigid transforms {t: [x,y,z], q: [x,y,z,w]} ---
const rotate = (q, v) => {
  const [x, y, z, w] = q;
  const [vx, vy, vz] = v;
  // v + 2 w (q x v) + 2 q x (q x v)
  const cx = y * vz - z * vy, cy = z * vx - x * vz, cz = x * vy - y * vx;
  const dx = y * cz - z * cy, dy = z * cx - x * cz, dz = x * cy - y * cx;
  return [vx + 2 * (w * cx + dx), vy + 2 * (w * cy + dy), vz + 2 * (w * cz + dz)];
};
const qmul = (a, b) => [
  a[3] * b[0] + a[0] * b[3] + a[1] * b[2] - a[2] * b[1],
  a[3] * b[1] - a[0] * b[2] + a[1] * b[3] + a[2] * b[0],
  a[3] * b[2] + a[0] * b[1] - a[1] * b[0] + a[2] * b[3],
  a[3] * b[3] - a[0] * b[0] - a[1] * b[1] - a[2] * b[2],
];
const apply = (T, p) => rotate(T.q, p).map((v, i) => v + T.t[i]);
const compose = (A, B) => ({ t: apply(A, B.t), q: qmul(A.q, B.q) });
const invert = (T) => {
  const q = [-T.q[0], -T.q[1], -T.q[2], T.q[3]];
  return { t: rotate(q, T.t).map((v) => -v), q };
};
const vec = (v) => [v?.x ?? 0, v?.y ?? 0, v?.z ?? 0];
const quat = (q) => (q ? [q.x ?? 0, q.y ?? 0, q.z ?? 0, q.w ?? 0] : [0, 0, 0, 1]);
const pose = (p) => ({ t: vec(p?.position), q: quat(p?.orientation) });
const rgba = (c) => [c?.r ?? 0, c?.g ?? 0, c?.b ?? 0, c?.a ?? 0];

// --- what arrives ---
const latest = {}; // topic -> decoded message
const tf = {}; // child -> { parent, T }
const trails = { commanded: [], corrected: [], actual: [] }; // flange poses in base
let toolSince = null;

const wanted = ["/tf", "/follower/airway", "/follower/tool", "/follower/arm", "/follower/state", "/follower/commanded", "/follower/corrected"];
const { client } = connect(url);
const subscriptions = new Map();
client.on("advertise", (channels) => {
  for (const channel of channels) {
    if (!wanted.includes(channel.topic) || [...subscriptions.values()].some((s) => s.topic === channel.topic)) continue;
    subscriptions.set(client.subscribe(channel.id), { topic: channel.topic, decode: decoderFor(channel, { defaults: true, longs: Number }) });
  }
});
client.on("error", (e) => fail(`connection: ${e?.message ?? e}`));
client.on("message", ({ subscriptionId, data }) => {
  const sub = subscriptions.get(subscriptionId);
  if (!sub) return;
  const message = sub.decode(new Uint8Array(data.buffer, data.byteOffset, data.byteLength));
  latest[sub.topic] = message;
  if (sub.topic === "/tf") {
    for (const t of message.transforms ?? []) {
      tf[t.child_frame_id] = { parent: t.parent_frame_id, T: { t: vec(t.translation), q: quat(t.rotation) } };
      if (t.child_frame_id === "flange") trails.actual.push(tf.flange.T);
    }
  } else if (sub.topic === "/follower/commanded" || sub.topic === "/follower/corrected") {
    trails[sub.topic.split("/")[2]].push(pose(message.pose));
  } else if (sub.topic === "/follower/tool" && toolSince === null) {
    toolSince = Date.now();
  }
});

function fail(why) {
  console.log(JSON.stringify({ failures: [why] }));
  process.exit(1);
}

// In `patient`: base -> patient comes in /tf; flange's parent is base.
function toPatient(frame) {
  const patientInBase = tf.patient?.parent === "base" ? tf.patient.T : null;
  if (!patientInBase) return null;
  const baseInPatient = invert(patientInBase);
  if (frame === "patient") return { t: [0, 0, 0], q: [0, 0, 0, 1] };
  if (frame === "base") return baseInPatient;
  if (frame === "flange" && tf.flange) return compose(baseInPatient, tf.flange.T);
  return null;
}

// Every entity of the scene updates, as plain geometry in `patient`.
function sceneInPatient() {
  const scene = { meshes: [], cylinders: [], spheres: [], lines: [], arrows: [], trails: {}, status: {} };
  let toolLength = 0;
  for (const topic of ["/follower/airway", "/follower/arm", "/follower/tool"]) {
    for (const e of latest[topic]?.entities ?? []) {
      const frame = toPatient(e.frame_id);
      if (!frame) continue;
      const at = (p) => compose(frame, pose(p));
      for (const m of e.triangles ?? []) {
        const T = at(m.pose);
        const positions = (m.points ?? []).flatMap((p) => apply(T, vec(p)));
        scene.meshes.push({ name: e.id, color: rgba(m.color), positions, indices: m.indices ?? [] });
      }
      for (const c of e.cylinders ?? []) {
        const T = at(c.pose);
        const size = vec(c.size);
        toolLength = Math.max(toolLength, size[2]);
        const from = apply(T, [0, 0, -size[2] / 2]);
        const to = apply(T, [0, 0, size[2] / 2]);
        scene.cylinders.push({ name: e.id, from, to, radius: size[0] / 2, color: rgba(c.color) });
      }
      for (const s of e.spheres ?? []) {
        scene.spheres.push({ name: e.id, center: at(s.pose).t, radius: vec(s.size)[0] / 2, color: rgba(s.color) });
      }
      for (const l of e.lines ?? []) {
        const T = at(l.pose);
        scene.lines.push({ name: e.id, points: (l.points ?? []).map((p) => apply(T, vec(p))), radius: l.thickness / 2, color: rgba(l.color) });
      }
      for (const a of e.arrows ?? []) {
        const T = at(a.pose);
        scene.arrows.push({ name: e.id, origin: T.t, direction: rotate(T.q, [1, 0, 0]), length: a.shaft_length + a.head_length, color: rgba(a.color) });
      }
    }
  }
  // The tool tip's path: each flange pose (in base) carried along the tool's axis.
  const base = toPatient("base");
  for (const [name, poses] of Object.entries(trails)) {
    scene.trails[name] = poses.map((p) => apply(base, apply(p, [0, 0, toolLength])));
  }
  const state = latest["/follower/state"] ?? {};
  const mode = typeof state.mode === "string" ? state.mode : Object.keys(state.mode ?? {})[0];
  scene.status = {
    mode,
    active: (latest["/follower/tool"]?.entities ?? []).find((e) => e.id === "constraints")?.arrows?.length ?? 0,
    clearanceMm: state.min_clearance_m == null ? null : state.min_clearance_m * 1e3,
    field: state.field ? `${state.field.patient_id}/${state.field.field_id}/v${state.field.version}` : null,
    tip: scene.trails.actual.at(-1) ?? null,
  };
  return scene;
}

const page = `<!doctype html><html><head><meta charset="utf-8"><title>drawing</title>
<style>body{margin:0;background:#15171c;font:15px sans-serif;color:#e8e8e8}
#status{position:absolute;left:16px;top:12px;white-space:pre;line-height:1.5}
.label{position:absolute;top:772px;color:#aab}</style>
<script type="importmap">{"imports":{"three":"/three.module.js"}}</script></head>
<body><div id="status"></div><div class="label" style="left:16px">the whole scene (patient frame)</div>
<div class="label" id="right">the tool, cut at the sagittal plane through its tip</div>
<script type="module">
import * as THREE from "three";
const scene = await (await fetch("/scene.json")).json();
const W = 1600, H = 800;
const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
renderer.setSize(W, H);
renderer.localClippingEnabled = true;
renderer.setScissorTest(true);
document.body.appendChild(renderer.domElement);
document.getElementById("right").style.left = (W / 2 + 16) + "px";
const color = (c) => new THREE.Color(c[0], c[1], c[2]);
const v3 = (p) => new THREE.Vector3(p[0], p[1], p[2]);
const tip = v3(scene.status.tip ?? [0, 0, 0]);
// The cut: keep what lies on the camera's far side of the sagittal plane through the tip.
const cut = new THREE.Plane(new THREE.Vector3(-1, 0, 0), tip.x);
function build(clipped) {
  // The close-up leaves the arm out (its flange joint would fill the view).
  const s = new THREE.Scene();
  s.add(new THREE.AmbientLight(0xffffff, 0.55));
  const drawn = { triangles: 0, cylinders: 0, spheres: 0, lines: 0, arrows: 0 };
  const planes = clipped ? [cut] : [];
  for (const m of scene.meshes) {
    const g = new THREE.BufferGeometry();
    g.setAttribute("position", new THREE.Float32BufferAttribute(m.positions, 3));
    g.setIndex(m.indices);
    g.computeVertexNormals();
    if (clipped) {
      // Cut open: opaque, the wall's two sides in two shades: its normals face the
      // tissue, so the side seen from the air (the back) is lit and the cut tissue's
      // inside is dark, and the channel reads as a channel. The d_safe shell is left out.
      if (m.name !== "airway") continue;
      for (const [side, shade] of [[THREE.BackSide, 1.0], [THREE.FrontSide, 0.4]]) {
        const c = color(m.color).multiplyScalar(shade);
        s.add(new THREE.Mesh(g, new THREE.MeshLambertMaterial({ color: c, side, clippingPlanes: planes })));
      }
    } else {
      s.add(new THREE.Mesh(g, new THREE.MeshLambertMaterial({ color: color(m.color), transparent: true,
        opacity: m.color[3], side: THREE.DoubleSide, depthWrite: false })));
    }
    drawn.triangles += m.indices.length / 3;
  }
  const solid = (c) => new THREE.MeshLambertMaterial({ color: color(c), transparent: c[3] < 1, opacity: c[3] });
  const rod = (a, b, r, c) => {
    const A = v3(a), B = v3(b), len = A.distanceTo(B);
    const mesh = new THREE.Mesh(new THREE.CylinderGeometry(r, r, len, 24), solid(c));
    mesh.position.copy(A.clone().add(B).multiplyScalar(0.5));
    mesh.quaternion.setFromUnitVectors(new THREE.Vector3(0, 1, 0), B.clone().sub(A).normalize());
    s.add(mesh);
  };
  for (const c of scene.cylinders) { rod(c.from, c.to, c.radius, c.color); drawn.cylinders += 1; }
  for (const sp of scene.spheres) {
    if (clipped && sp.name === "ur5e") continue;
    const mesh = new THREE.Mesh(new THREE.SphereGeometry(sp.radius, 20, 14), solid(sp.color));
    mesh.position.copy(v3(sp.center));
    s.add(mesh);
    drawn.spheres += 1;
  }
  for (const l of scene.lines) {
    if (clipped && l.name === "ur5e") continue;
    for (let i = 1; i < l.points.length; i++) rod(l.points[i - 1], l.points[i], l.radius, l.color);
    drawn.lines += 1;
  }
  for (const a of scene.arrows) {
    s.add(new THREE.ArrowHelper(v3(a.direction).normalize(), v3(a.origin), a.length, color(a.color), 0.003, 0.002));
    drawn.arrows += 1;
  }
  const trailColors = { commanded: 0x3c78ff, corrected: 0xffa000, actual: 0x28aa46 };
  for (const [name, points] of Object.entries(scene.trails)) {
    if (points.length < 2) continue;
    const g = new THREE.BufferGeometry().setFromPoints(points.map(v3));
    s.add(new THREE.Line(g, new THREE.LineBasicMaterial({ color: trailColors[name] })));
  }
  return { s, drawn };
}
// Cameras look from the patient's side (+x), z up.
function view(s, x, target, distance, fov) {
  const camera = new THREE.PerspectiveCamera(fov, (W / 2) / H, distance / 100, distance * 20);
  camera.up.set(0, 0, 1);
  camera.position.copy(target.clone().add(new THREE.Vector3(distance, distance * 0.35, distance * 0.25)));
  camera.lookAt(target);
  const light = new THREE.DirectionalLight(0xffffff, 0.9);
  light.position.copy(camera.position);
  s.add(light);
  renderer.setViewport(x, 0, W / 2, H);
  renderer.setScissor(x, 0, W / 2, H);
  renderer.render(s, camera);
}
const whole = build(false), close = build(true);
const bounds = new THREE.Box3();
for (const m of scene.meshes) for (let i = 0; i < m.positions.length; i += 3) bounds.expandByPoint(new THREE.Vector3(m.positions[i], m.positions[i + 1], m.positions[i + 2]));
for (const sp of scene.spheres) bounds.expandByPoint(v3(sp.center));
const size = bounds.getSize(new THREE.Vector3()).length();
view(whole.s, 0, bounds.getCenter(new THREE.Vector3()), size * 1.1, 40);
view(close.s, W / 2, tip, 0.12, 40);
const st = scene.status;
document.getElementById("status").textContent =
  "mode " + st.mode + "   active constraints " + st.active + "\\n" +
  "least clearance " + (st.clearanceMm == null ? "-" : st.clearanceMm.toFixed(2) + " mm") + "   field " + st.field;
const d = whole.drawn;
document.title = "drew " + d.triangles + " triangles, " + d.cylinders + " cylinders, " + d.spheres + " spheres, " +
  d.lines + " lines, " + d.arrows + " arrows";
</script></body></html>`;

function serve(scene) {
  const three = path.join(here, "node_modules/three/build");
  const files = {
    "/": ["text/html", page],
    "/scene.json": ["application/json", JSON.stringify(scene)],
    "/three.module.js": ["text/javascript", fs.readFileSync(path.join(three, "three.module.js"))],
    "/three.core.js": ["text/javascript", fs.readFileSync(path.join(three, "three.core.js"))],
  };
  const server = http.createServer((req, res) => {
    const file = files[req.url];
    if (!file) {
      res.writeHead(404).end();
      return;
    }
    res.writeHead(200, { "content-type": file[0] }).end(file[1]);
  });
  return new Promise((resolve) => server.listen(0, "127.0.0.1", () => resolve(server)));
}

function run(program, argv) {
  return new Promise((resolve) => {
    execFile(program, argv, { timeout: 120_000, maxBuffer: 64 << 20 }, (error, stdout, stderr) => resolve({ error, stdout, stderr }));
  });
}

async function picture() {
  client.close();
  const scene = sceneInPatient();
  const server = await serve(scene);
  const address = `http://127.0.0.1:${server.address().port}/`;
  const profile = fs.mkdtempSync(path.join(os.tmpdir(), "telefield-snapshot-"));
  // As deploy/check-report.sh starts it: this closed network refuses Chromium's own hosts.
  const flags = ["--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync", `--user-data-dir=${profile}`,
    "--virtual-time-budget=15000", "--window-size=1600,800", "--hide-scrollbars"];
  const dom = await run(chromium, [...flags, "--dump-dom", address]);
  const title = /<title>([^<]*)<\/title>/.exec(dom.stdout ?? "")?.[1] ?? "";
  const shot = await run(chromium, [...flags, `--screenshot=${path.resolve(out)}`, address]);
  server.close();
  fs.rmSync(profile, { recursive: true, force: true });
  const failures = [];
  if (dom.error) failures.push(`chromium: ${dom.error.message}`);
  if (shot.error) failures.push(`chromium: ${shot.error.message}`);
  const counts = /^drew (\d+) triangles, (\d+) cylinders, (\d+) spheres, (\d+) lines, (\d+) arrows$/.exec(title);
  if (!counts) failures.push(`the page did not draw (its title: ${title || "nothing"})`);
  else if (Number(counts[1]) === 0 || Number(counts[2]) === 0 || Number(counts[4]) === 0) failures.push(`missing from the picture: ${title}`);
  if (!fs.existsSync(out) || fs.statSync(out).size < 10_000) failures.push(`no picture was written to ${out}`);
  const trailPoints = Object.fromEntries(Object.entries(scene.trails).map(([k, v]) => [k, v.length]));
  console.log(JSON.stringify({ picture: out, drew: title, status: scene.status, trail_points: trailPoints, failures }, null, 1));
  process.exit(failures.length === 0 ? 0 : 1);
}

const started = Date.now();
const tick = setInterval(() => {
  const ready = latest["/follower/airway"] && latest["/follower/arm"] && toolSince !== null && toPatient("flange");
  if (ready && Date.now() - toolSince >= watchS * 1000) {
    clearInterval(tick);
    picture();
  } else if (Date.now() - started > seconds * 1000) {
    clearInterval(tick);
    const missing = ["/follower/airway", "/follower/arm", "/follower/tool", "/tf"].filter((t) => !latest[t]);
    fail(`no whole scene within ${seconds} s (missing: ${missing.join(", ") || "the patient or flange frame"})`);
  }
}, 200);
