// The dashboard's 3-D view (three.js, vendored): the map's voxels as points a voxel wide in the
// palette's colours, the classes the legend hides left out (the ceiling hidden by default), the objects as
// boxes, the agents as camera frustums with their trails. It reads the page's state (dashboard.js)
// and the same REST routes; it loads the voxels when shown and again when the map's seq moves.
import * as THREE from "three";
import { OrbitControls } from "/dashboard/vendor/three/OrbitControls.js";

const CAMERA_HFOV_RAD = (79 * Math.PI) / 180;  // a frustum drawn as the simulator's and a Kinect's camera
const FRUSTUM_M = 0.5;
const RELOAD_S = 2.0;  // at most one voxel reload per this while the map changes
// While the camera moves, at most this many voxels are drawn (a uniform sample: the points are
// stored in a shuffled order and the first ones drawn), all of them once it stops: a software
// renderer draws about 2.4M points a second (docs/PERFORMANCE.md), so orbiting stays near 30 fps.
const MOTION_POINTS = 60_000;
const view = {
  on: false, renderer: null, scene: null, camera: null, controls: null, content: null,
  mapId: null, seq: null, loading: false, loadedAt: 0, showCeiling: false, points: null, moving: false, dirty: true,
};
window.tcsmDashboard.view3d = { firstDrawMs: null, voxels: 0, drawn: 0, frames: 0, objects: 0, agents: 0 };

function init() {
  const host = document.getElementById("view3d");
  view.renderer = new THREE.WebGLRenderer({ antialias: false, preserveDrawingBuffer: true });
  view.renderer.setPixelRatio(window.devicePixelRatio || 1);
  host.appendChild(view.renderer.domElement);
  view.scene = new THREE.Scene();
  view.scene.background = new THREE.Color(0x0e0f12);
  view.camera = new THREE.PerspectiveCamera(55, 1, 0.05, 500);
  view.camera.up.set(0, 0, 1);  // the map is z-up
  view.controls = new OrbitControls(view.camera, view.renderer.domElement);
  view.controls.enableDamping = false;
  view.controls.addEventListener("start", () => { view.moving = true; });
  view.controls.addEventListener("end", () => { view.moving = false; view.dirty = true; });
  view.controls.addEventListener("change", () => { view.dirty = true; });
  resize();
  window.addEventListener("resize", resize);
  // Drawn when something changed (the camera, the content, the size), not every frame: an idle
  // view costs nothing.
  const frame = () => {
    if (view.on) {
      const moving = view.moving || view.controls.autoRotate;
      view.controls.update();
      if (view.dirty || moving) {
        if (view.points) view.points.geometry.setDrawRange(0, moving ? MOTION_POINTS : Infinity);
        view.renderer.render(view.scene, view.camera);
        view.dirty = false;
        window.tcsmDashboard.view3d.frames += 1;
      }
    }
    requestAnimationFrame(frame);
  };
  requestAnimationFrame(frame);
}

function resize() {
  if (!view.renderer) return;
  const host = document.getElementById("view3d");
  const width = Math.max(host.clientWidth, 1), height = Math.max(host.clientHeight, 1);
  view.renderer.setSize(width, height, false);
  view.camera.aspect = width / height;
  view.camera.updateProjectionMatrix();
  view.dirty = true;
}

function hiddenClasses() {  // the legend's hidden classes, and the ceiling unless asked for
  const hidden = new Set(state.hidden);
  if (!view.showCeiling) {
    for (const [id, name] of Object.entries(state.names)) if (String(name).toLowerCase() === "ceiling") hidden.add(Number(id));
  }
  return hidden;
}

async function load() {
  if (view.loading || !state.mapId) return;
  view.loading = true;
  const started = performance.now(), mapId = state.mapId;
  try {
    const answer = await api(`/v1/maps/${encodeURIComponent(mapId)}/voxels?fields=index,label,confidence`);
    if (mapId !== state.mapId) return;
    const info = await api(`/v1/maps/${encodeURIComponent(mapId)}`);
    build(wireArray(answer.index).data, wireArray(answer.label).data, info.voxel_size_m, mapId !== view.mapId);
    view.mapId = mapId;
    view.seq = answer.seq;
    view.renderer.render(view.scene, view.camera);
    view.renderer.getContext().finish();  // drawn, not queued: the first draw's time is the user's wait
    const stats = window.tcsmDashboard.view3d;
    if (stats.firstDrawMs === null) stats.firstDrawMs = performance.now() - started;
    stats.lastLoadMs = performance.now() - started;
  } catch (error) {
    status(String(error.message || error), true);
  } finally {
    view.loading = false;
    view.loadedAt = Date.now();
  }
}

function build(index, label, voxelM, newMap) {
  if (view.content) {
    view.scene.remove(view.content);
    view.content.traverse((o) => { if (o.geometry) o.geometry.dispose(); if (o.material) o.material.dispose(); });
  }
  const group = new THREE.Group();
  const hidden = hiddenClasses(), n = label.length;
  let shown = 0;
  for (let k = 0; k < n; k++) if (!hidden.has(label[k])) shown++;
  // One point per voxel, a voxel wide on screen at its distance (square sprites): a 200k-voxel map
  // orbits smoothly even on a software renderer, where 200k cubes (2.4M triangles) crawl.
  const positions = new Float32Array(3 * shown), colours = new Float32Array(3 * shown);
  const colour = new THREE.Color();
  const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
  let m = 0;
  for (let k = 0; k < n; k++) {
    const c = label[k];
    if (hidden.has(c)) continue;
    const x = (index[3 * k] + 0.5) * voxelM, y = (index[3 * k + 1] + 0.5) * voxelM, z = (index[3 * k + 2] + 0.5) * voxelM;
    positions[3 * m] = x; positions[3 * m + 1] = y; positions[3 * m + 2] = z;
    const rgb = c === GEOMETRY ? GEOMETRY_RGB : (state.colours[c] || UNKNOWN_RGB);
    colour.setRGB(rgb[0] / 255, rgb[1] / 255, rgb[2] / 255, THREE.SRGBColorSpace);
    colours[3 * m] = colour.r; colours[3 * m + 1] = colour.g; colours[3 * m + 2] = colour.b;
    lo[0] = Math.min(lo[0], x); lo[1] = Math.min(lo[1], y); lo[2] = Math.min(lo[2], z);
    hi[0] = Math.max(hi[0], x); hi[1] = Math.max(hi[1], y); hi[2] = Math.max(hi[2], z);
    m++;
  }
  shuffle(positions, colours, m);
  const geometry = new THREE.BufferGeometry();
  geometry.setAttribute("position", new THREE.BufferAttribute(positions, 3));
  geometry.setAttribute("color", new THREE.BufferAttribute(colours, 3));
  const points = new THREE.Points(geometry, new THREE.PointsMaterial({ size: voxelM * 1.2, sizeAttenuation: true,
                                                                       vertexColors: true }));
  group.add(points);
  view.points = points;
  // The objects: a box each in its class colour.
  for (const o of state.objects) {
    if (hidden.has(o.label)) continue;
    const size = o.bbox_max_W.map((v, k) => Math.max(v - o.bbox_min_W[k], voxelM));
    const box = new THREE.LineSegments(new THREE.EdgesGeometry(new THREE.BoxGeometry(...size)),
      new THREE.LineBasicMaterial({ color: new THREE.Color(...(state.colours[o.label] || UNKNOWN_RGB).map((v) => v / 255)) }));
    box.position.set(...o.bbox_min_W.map((v, k) => (v + o.bbox_max_W[k]) / 2));
    group.add(box);
  }
  // The agents: the camera's frustum at its pose, and its trail.
  for (const a of state.agents) {
    const colourOf = new THREE.Color(a.colour[0] / 255, a.colour[1] / 255, a.colour[2] / 255);
    if (a.trail_W.length > 1) {
      group.add(new THREE.Line(new THREE.BufferGeometry().setFromPoints(a.trail_W.map((p) => new THREE.Vector3(...p))),
        new THREE.LineBasicMaterial({ color: colourOf })));
    }
    if (a.T_W_S) group.add(frustum(a.T_W_S, colourOf));
  }
  view.scene.add(group);
  view.content = group;
  view.dirty = true;
  const stats = window.tcsmDashboard.view3d;
  stats.voxels = n; stats.drawn = m; stats.motionPoints = Math.min(m, MOTION_POINTS); stats.objects = state.objects.filter((o) => !hidden.has(o.label)).length;
  stats.agents = state.agents.length;
  if (newMap && m) {  // look at the map from above its south-west, once per map
    const centre = new THREE.Vector3((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (lo[2] + hi[2]) / 2);
    const span = Math.max(hi[0] - lo[0], hi[1] - lo[1], 2);
    view.controls.target.copy(centre);
    view.camera.position.set(centre.x - 0.6 * span, centre.y - 0.8 * span, centre.z + 0.9 * span);
    view.controls.update();
  }
}

function shuffle(positions, colours, count) {  // in place, the same order every time (a fixed seed)
  let seed = 20261224;
  for (let k = count - 1; k > 0; k--) {
    seed = (Math.imul(seed, 1664525) + 1013904223) >>> 0;
    const j = seed % (k + 1);
    for (let a = 0; a < 3; a++) {
      const p = positions[3 * k + a]; positions[3 * k + a] = positions[3 * j + a]; positions[3 * j + a] = p;
      const c = colours[3 * k + a]; colours[3 * k + a] = colours[3 * j + a]; colours[3 * j + a] = c;
    }
  }
}

function frustum(T, colour) {  // lines from the optical centre to the four corners a metre ahead, scaled
  const tanX = Math.tan(CAMERA_HFOV_RAD / 2), tanY = tanX * 0.75;
  const centre = new THREE.Vector3(T[0][3], T[1][3], T[2][3]);
  const corner = (sx, sy) => {
    const x = sx * tanX * FRUSTUM_M, y = sy * tanY * FRUSTUM_M, z = FRUSTUM_M;  // optical axes: z ahead, y down
    return new THREE.Vector3(T[0][0] * x + T[0][1] * y + T[0][2] * z + T[0][3],
      T[1][0] * x + T[1][1] * y + T[1][2] * z + T[1][3], T[2][0] * x + T[2][1] * y + T[2][2] * z + T[2][3]);
  };
  const c = [corner(-1, -1), corner(1, -1), corner(1, 1), corner(-1, 1)];
  const points = [centre, c[0], centre, c[1], centre, c[2], centre, c[3], c[0], c[1], c[1], c[2], c[2], c[3], c[3], c[0]];
  return new THREE.LineSegments(new THREE.BufferGeometry().setFromPoints(points), new THREE.LineBasicMaterial({ color: colour }));
}

function show(on) {
  view.on = on;
  document.getElementById("view3d").hidden = !on;
  document.getElementById("map-canvas").hidden = on;
  const button = document.getElementById("view-3d");
  button.setAttribute("aria-pressed", String(on));
  button.textContent = on ? "top view" : "3-D";
  document.getElementById("show-ceiling-label").hidden = !on;
  if (on) {
    if (!view.renderer) init();
    resize();
    load();
  } else if (typeof draw === "function") draw();
}

// Follow the page: a new map, a moved seq (at most every RELOAD_S), hidden classes.
setInterval(() => {
  if (!view.on || view.loading) return;
  const moved = state.mapId !== view.mapId || (state.top && state.top.seq !== view.seq);
  if (moved && Date.now() - view.loadedAt > RELOAD_S * 1000) load();
}, 250);
document.getElementById("view-3d").addEventListener("click", () => show(!view.on));
document.getElementById("show-ceiling").addEventListener("change", (e) => { view.showCeiling = e.target.checked; load(); });
document.getElementById("legend").addEventListener("click", () => { if (view.on) setTimeout(load, 0); });
window.tcsm3d = { show, load, view };
