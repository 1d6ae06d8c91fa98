// The jaxrov twin's 3D view (issue 35): the site model, the vehicle's avatar, its virtual
// forward camera, beside the 2D map. An ES module over the vendored three.js (no CDN).
// It reads what twin.js keeps (window.twin) after each WebSocket message ("twin:update").
// If WebGL or a model fails, only this panel says so: the 2D view is a separate script.
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
import { OBJLoader } from "three/addons/loaders/OBJLoader.js";
import { PLYLoader } from "three/addons/loaders/PLYLoader.js";

const $ = (id) => document.getElementById(id);
const num = (v) => typeof v === "number" && isFinite(v);

// ---- frames: the one NED -> three.js conversion ------------------------------------------
// NED: x north, y east, z down (metres), heading from north, clockwise seen from above.
// three.js: right-handed, y up. We map (north, east, down) -> (x, y, z) = (east, -down, -north):
// east to the right, up is up, north into the screen (-z, where three's cameras look).
function toThree(n, e, d) {
  return new THREE.Vector3(e, -d, -n);
}
// the same map as a matrix (its columns: the NED axes in three.js), for the site's transform
const NED_TO_THREE = new THREE.Matrix4().makeBasis(toThree(1, 0, 0), toThree(0, 1, 0), toThree(0, 0, 1));
// A heading psi turns the vehicle's forward (cos psi, sin psi, 0) NED = (sin psi, 0, -cos psi)
// three: from three's forward (0, 0, -1) that is a rotation of -psi about three's y axis.
const headingToYaw = (psi) => -psi;

// ---- the vehicle and its camera ------------------------------------------------------------
// BlueROV2 Heavy's outline as Blue Robotics publishes it: 457 mm long, 575 mm wide, 254 mm
// high (docs/twin3d.md: not re-read this session).
const ROV = { length_m: 0.457, width_m: 0.575, height_m: 0.254 };
// Blue Robotics Low-Light HD USB camera behind the BlueROV2's dome: 80 deg horizontal field of
// view underwater (64 deg vertical at 4:3); docs/twin3d.md says where this comes from.
const CAMERA = { hfov_deg: 80, aspect: 4 / 3 };
const vfovDeg = (h, aspect) => (2 * Math.atan(Math.tan((h * Math.PI) / 360) / aspect) * 180) / Math.PI;
const FOG_FAR_M = 18; // the virtual camera sees this far in the harbour's water
const AVATAR_LAYER = 1; // drawn in the overview, not in the vehicle's own camera
// A large site is drawn twice over, each copy for one camera (software WebGL is vertex-bound):
// the full mesh cut in tiles, so the virtual camera draws only the tiles in its view; a
// vertex-clustered copy for the overview, whose cells are ~4 px on screen (the paper also
// downsampled its photogrammetry for its Unity twin).
const SITE_CAMERA_LAYER = 2, SITE_OVERVIEW_LAYER = 3;
const LARGE_SITE_TRIANGLES = 20000, OVERVIEW_TRIANGLES = 40000, TILES = 8;

const t3 = (window.twin3d = {
  ready: false, error: null, site: null, siteError: null, frames: 0, rate: 0, renderMs: null,
  mode: "orbit", avatar: null, camera: CAMERA, rov: ROV,
});

function fail(where, e) {
  const msg = `${where}: ${e && e.message ? e.message : e}`;
  const el = $("err3d");
  el.hidden = false;
  el.textContent = el.textContent ? el.textContent + "\n" + msg : msg;
  return msg;
}

function buildAvatar() {
  const g = new THREE.Group();
  const body = new THREE.Mesh(
    new THREE.BoxGeometry(ROV.width_m, ROV.height_m, ROV.length_m), // x width, y height, z length
    new THREE.MeshLambertMaterial({ color: 0x1565c0 }),
  );
  const dome = new THREE.Mesh(
    new THREE.SphereGeometry(0.06, 16, 8),
    new THREE.MeshLambertMaterial({ color: 0xffeb3b, emissive: 0x554400 }),
  );
  dome.position.set(0, 0.03, -ROV.length_m / 2); // the camera dome, at the bow (-z forward)
  const fin = new THREE.Mesh( // the buoyancy block on top, shorter: front/back readable
    new THREE.BoxGeometry(ROV.width_m * 0.5, 0.05, ROV.length_m * 0.7),
    new THREE.MeshLambertMaterial({ color: 0xeeeeee }),
  );
  fin.position.set(0, ROV.height_m / 2 + 0.025, 0.03);
  g.add(body, dome, fin);
  const pole = new THREE.Line( // a thread to the surface: where the vehicle is, from afar
    new THREE.BufferGeometry().setFromPoints([new THREE.Vector3(0, 0, 0), new THREE.Vector3(0, 1, 0)]),
    new THREE.LineBasicMaterial({ color: 0x0d47a1 }),
  );
  g.add(pole);
  g.traverse((o) => o.layers.set(AVATAR_LAYER));
  return { group: g, pole };
}

// ---- the scene -----------------------------------------------------------------------------
let renderer, camRenderer, scene, overview, vcam, controls, avatar, dynamic, staticGroup;
let siteGroup = null, floorDepth = 6, dirty = true, staticKey = null, trailLine, predLine;
let fixPts, rejPts, sonarPts, mapGroup, mapKey = null, trailCount = 0, trailEpoch = null;
const arrivals = [];

function lineOf(color, max) {
  const geo = new THREE.BufferGeometry();
  geo.setAttribute("position", new THREE.BufferAttribute(new Float32Array(3 * max), 3));
  geo.setDrawRange(0, 0);
  return new THREE.Line(geo, new THREE.LineBasicMaterial({ color }));
}
function pointsOf(color, size, max) {
  const geo = new THREE.BufferGeometry();
  geo.setAttribute("position", new THREE.BufferAttribute(new Float32Array(3 * max), 3));
  geo.setDrawRange(0, 0);
  return new THREE.Points(geo, new THREE.PointsMaterial({ color, size, sizeAttenuation: true }));
}
// write NED points [[n, e(, d)]...] into a line/points buffer (growing it when needed)
function setPoints(obj, pts, depth, from = 0) {
  let attr = obj.geometry.getAttribute("position");
  if (pts.length > attr.count) {
    const grown = new THREE.BufferAttribute(new Float32Array(3 * Math.max(pts.length, 2 * attr.count)), 3);
    grown.array.set(attr.array.subarray(0, 3 * from));
    obj.geometry.setAttribute("position", grown);
    attr = grown;
  }
  for (let i = from; i < pts.length; i++) {
    const p = pts[i];
    const v = toThree(p[0], p[1], num(p[2]) && p.length > 2 && obj.userData.ownDepth ? p[2] : depth);
    attr.setXYZ(i, v.x, v.y, v.z);
  }
  attr.needsUpdate = true;
  obj.geometry.setDrawRange(0, pts.length);
  obj.geometry.computeBoundingSphere();
}

function init() {
  const canvas = $("overview");
  try {
    renderer = new THREE.WebGLRenderer({ canvas, antialias: false });
    camRenderer = new THREE.WebGLRenderer({ canvas: $("vcam"), antialias: false });
  } catch (e) {
    t3.error = fail("3D view unavailable (WebGL could not start; the 2D map still works)", e);
    $("status3d").textContent = "no WebGL";
    return false;
  }
  renderer.setPixelRatio(1);
  camRenderer.setPixelRatio(1);
  scene = new THREE.Scene();
  scene.add(new THREE.HemisphereLight(0xdde8ff, 0x445544, 1.6));
  const sun = new THREE.DirectionalLight(0xffffff, 1.4);
  sun.position.copy(toThree(-10, -20, -40));
  scene.add(sun);
  overview = new THREE.PerspectiveCamera(50, canvas.width / canvas.height, 0.1, 500);
  overview.layers.enable(AVATAR_LAYER);
  overview.layers.enable(SITE_OVERVIEW_LAYER);
  controls = new OrbitControls(overview, canvas);
  controls.addEventListener("change", () => (dirty = true));
  vcam = new THREE.PerspectiveCamera(vfovDeg(CAMERA.hfov_deg, CAMERA.aspect), CAMERA.aspect, 0.05, FOG_FAR_M + 2);
  vcam.layers.enable(SITE_CAMERA_LAYER);
  avatar = buildAvatar();
  avatar.group.add(vcam);
  vcam.position.set(0, 0.03, -ROV.length_m / 2 - 0.01); // behind the dome, looking forward (-z)
  avatar.group.visible = false;
  scene.add(avatar.group);
  staticGroup = new THREE.Group();
  dynamic = new THREE.Group();
  scene.add(staticGroup, dynamic);
  trailLine = lineOf(0x1f77b4, 4096);
  predLine = lineOf(0xe377c2, 256);
  fixPts = pointsOf(0x888888, 0.12, 4096);
  rejPts = pointsOf(0xd62728, 0.35, 1024);
  sonarPts = pointsOf(0xffd600, 0.15, 5000);
  sonarPts.userData.ownDepth = true;
  mapGroup = new THREE.Group();
  dynamic.add(trailLine, predLine, fixPts, rejPts, sonarPts, mapGroup);
  $("cam-mode").addEventListener("change", (ev) => setMode(ev.target.value));
  t3.ready = true;
  return true;
}

function setMode(mode) {
  t3.mode = mode === "follow" ? "follow" : "orbit";
  controls.enabled = t3.mode === "orbit";
  if ($("cam-mode").value !== t3.mode) $("cam-mode").value = t3.mode;
  if (t3.mode === "orbit" && t3.home) {
    overview.position.copy(t3.home.position);
    controls.target.copy(t3.home.target);
    controls.update();
  }
  dirty = true;
}
t3.setMode = (m) => setMode(m);

function column(n, e, r, d0, d1, material) {
  const m = new THREE.Mesh(new THREE.CylinderGeometry(r, r, d1 - d0, 24, 1, false), material);
  m.position.copy(toThree(n, e, (d0 + d1) / 2));
  return m;
}

// the mission's geometry: workspace, gate, virtual obstacles as columns, water surface
function buildStatic(st) {
  staticGroup.clear();
  const ws = st.workspace_ned;
  if (!ws || !ws.length) return;
  const depth = num(st.depth_m) ? st.depth_m : 0;
  const outline = (d, color) => {
    const pts = ws.concat([ws[0]]).map((p) => toThree(p[0], p[1], d));
    staticGroup.add(new THREE.Line(new THREE.BufferGeometry().setFromPoints(pts), new THREE.LineBasicMaterial({ color })));
  };
  outline(0, 0x99aabb);
  outline(depth, 0x222222);
  if (st.gate_ned) {
    const [a, b] = st.gate_ned;
    const gate = new THREE.Mesh(
      new THREE.PlaneGeometry(Math.hypot(b[0] - a[0], b[1] - a[1]), Math.max(1, floorDepth)),
      new THREE.MeshBasicMaterial({ color: 0x2ca02c, transparent: true, opacity: 0.25, side: THREE.DoubleSide, depthWrite: false }),
    );
    gate.position.copy(toThree((a[0] + b[0]) / 2, (a[1] + b[1]) / 2, floorDepth / 2));
    gate.rotation.y = headingToYaw(Math.atan2(b[1] - a[1], b[0] - a[0]) - Math.PI / 2);
    staticGroup.add(gate);
  }
  const obsMat = new THREE.MeshLambertMaterial({ color: 0xc0392b, transparent: true, opacity: 0.55 });
  const ringMat = new THREE.LineBasicMaterial({ color: 0x555555 });
  (st.obstacles_ned || []).forEach((c, i) => {
    const r = (st.obstacle_radii_m || [])[i] || 0.5;
    staticGroup.add(column(c[0], c[1], r, 0, floorDepth, obsMat));
    if (num(st.safety_radius_m)) { // the inflated radius, a circle at the mission depth
      const R = r + st.safety_radius_m, pts = [];
      for (let k = 0; k <= 48; k++) pts.push(toThree(c[0] + R * Math.cos((k * Math.PI) / 24), c[1] + R * Math.sin((k * Math.PI) / 24), depth));
      staticGroup.add(new THREE.Line(new THREE.BufferGeometry().setFromPoints(pts), ringMat));
    }
  });
  let nmin = Infinity, nmax = -Infinity, emin = Infinity, emax = -Infinity;
  for (const [n, e] of ws) { nmin = Math.min(nmin, n); nmax = Math.max(nmax, n); emin = Math.min(emin, e); emax = Math.max(emax, e); }
  const surf = new THREE.Mesh(
    new THREE.PlaneGeometry(emax - emin + 12, nmax - nmin + 12),
    new THREE.MeshBasicMaterial({ color: 0x4fc3f7, transparent: true, opacity: 0.12, side: THREE.DoubleSide, depthWrite: false }),
  );
  surf.rotation.x = -Math.PI / 2; // a plane in three's x-y, laid on the surface (NED d = 0)
  surf.position.copy(toThree((nmin + nmax) / 2, (emin + emax) / 2, 0));
  staticGroup.add(surf);
  if (!siteGroup) {
    const grid = new THREE.GridHelper(Math.max(nmax - nmin, emax - emin) + 10, Math.round(Math.max(nmax - nmin, emax - emin) + 10), 0x8899aa, 0xc8d0d8);
    grid.position.copy(toThree((nmin + nmax) / 2, (emin + emax) / 2, floorDepth));
    staticGroup.add(grid);
  }
  // the overview's home: from the south-west, above, looking at the workspace's middle
  const cn = (nmin + nmax) / 2, ce = (emin + emax) / 2, r = Math.max(nmax - nmin, emax - emin);
  t3.home = { position: toThree(cn - 0.95 * r, ce - 0.55 * r, -0.85 * r), target: toThree(cn, ce, depth) };
  const homeKey = JSON.stringify([ws, depth]); // refit for a new workspace, keep the user's view otherwise
  if (t3.mode === "orbit" && homeKey !== t3.homeKey) setMode("orbit");
  t3.homeKey = homeKey;
}

// ---- the site model ------------------------------------------------------------------------
function countTriangles(root) {
  let tris = 0, points = 0;
  root.traverse((o) => {
    const g = o.geometry;
    if (!g || !g.getAttribute("position")) return;
    if (o.isPoints) points += g.getAttribute("position").count;
    else if (o.isMesh) tris += (g.index ? g.index.count : g.getAttribute("position").count) / 3;
  });
  return { triangles: Math.round(tris), points };
}

// the horizontal axes of a model: the two of its local axes with the largest extent
function extent(pos) {
  const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
  for (let i = 0; i < pos.count; i++) for (let k = 0; k < 3; k++) { const v = pos.getComponent(i, k); if (v < lo[k]) lo[k] = v; if (v > hi[k]) hi[k] = v; }
  const order = [0, 1, 2].sort((a, b) => hi[b] - lo[b] - (hi[a] - lo[a]));
  return { lo, hi, u: order[0], v: order[1] };
}
function subMesh(mesh, index, layer) {
  const g = new THREE.BufferGeometry();
  for (const [name, attr] of Object.entries(mesh.geometry.attributes)) g.setAttribute(name, attr); // shared: uploaded once
  g.setIndex(new THREE.BufferAttribute(index, 1));
  const pos = g.getAttribute("position"), box = new THREE.Box3(), p = new THREE.Vector3();
  for (let i = 0; i < index.length; i++) box.expandByPoint(p.fromBufferAttribute(pos, index[i]));
  g.boundingBox = box;
  g.boundingSphere = box.getBoundingSphere(new THREE.Sphere());
  const m = new THREE.Mesh(g, mesh.material);
  m.matrix.copy(mesh.matrix); m.matrixAutoUpdate = mesh.matrixAutoUpdate;
  m.position.copy(mesh.position); m.quaternion.copy(mesh.quaternion); m.scale.copy(mesh.scale);
  m.layers.set(layer);
  return m;
}
// the full mesh in TILES x TILES tiles (by triangle centroid over the horizontal axes)
function tiles(mesh, ext) {
  const idx = mesh.geometry.index.array, pos = mesh.geometry.getAttribute("position"), nt = idx.length / 3;
  const { lo, hi, u, v } = ext, tile = new Uint16Array(nt), counts = new Uint32Array(TILES * TILES);
  const cu = (hi[u] - lo[u]) / TILES || 1, cv = (hi[v] - lo[v]) / TILES || 1;
  for (let t = 0; t < nt; t++) {
    let su = 0, sv = 0;
    for (let k = 0; k < 3; k++) { su += pos.getComponent(idx[3 * t + k], u); sv += pos.getComponent(idx[3 * t + k], v); }
    const i = Math.min(TILES - 1, Math.floor((su / 3 - lo[u]) / cu)), j = Math.min(TILES - 1, Math.floor((sv / 3 - lo[v]) / cv));
    tile[t] = i * TILES + j; counts[tile[t]]++;
  }
  const parts = Array.from(counts, (c) => new Uint32Array(3 * c)), fill = new Uint32Array(TILES * TILES);
  for (let t = 0; t < nt; t++) { const k = tile[t]; parts[k].set(idx.subarray(3 * t, 3 * t + 3), 3 * fill[k]++); }
  return parts.filter((a) => a.length).map((a) => subMesh(mesh, a, SITE_CAMERA_LAYER));
}
// vertex clustering: every vertex snaps to the first vertex of its grid cell, collapsed
// triangles go; the cell is sized for about OVERVIEW_TRIANGLES triangles
function clustered(mesh, ext) {
  const idx = mesh.geometry.index.array, pos = mesh.geometry.getAttribute("position");
  const { lo, hi, u, v } = ext, w = [0, 1, 2].find((k) => k !== u && k !== v);
  const cell = Math.sqrt(((hi[u] - lo[u]) * (hi[v] - lo[v])) / (OVERVIEW_TRIANGLES / 2)) || 1;
  const nu = Math.floor((hi[u] - lo[u]) / cell) + 1, nv = Math.floor((hi[v] - lo[v]) / cell) + 1;
  const rep = new Uint32Array(pos.count), first = new Map();
  for (let i = 0; i < pos.count; i++) {
    const key = Math.floor((pos.getComponent(i, u) - lo[u]) / cell) + nu * (Math.floor((pos.getComponent(i, v) - lo[v]) / cell)
      + nv * Math.floor((pos.getComponent(i, w) - lo[w]) / cell));
    let r = first.get(key);
    if (r === undefined) { r = i; first.set(key, i); }
    rep[i] = r;
  }
  const out = new Uint32Array(idx.length);
  let n = 0;
  for (let t = 0; t < idx.length; t += 3) {
    const a = rep[idx[t]], b = rep[idx[t + 1]], c = rep[idx[t + 2]];
    if (a !== b && b !== c && a !== c) { out[n++] = a; out[n++] = b; out[n++] = c; }
  }
  return subMesh(mesh, out.slice(0, n), SITE_OVERVIEW_LAYER);
}
function splitLarge(root) {
  const large = [];
  root.traverse((o) => { // (a multi-material mesh keeps its groups: left whole)
    if (o.isMesh && !Array.isArray(o.material) && o.geometry.index && o.geometry.index.count / 3 > LARGE_SITE_TRIANGLES) large.push(o);
  });
  let overviewTris = 0;
  for (const mesh of large) {
    const ext = extent(mesh.geometry.getAttribute("position"));
    const parent = mesh.parent, lod = clustered(mesh, ext);
    parent.remove(mesh);
    parent.add(lod, ...tiles(mesh, ext));
    overviewTris += lod.geometry.index.count / 3;
  }
  return { split: large.length, overviewTriangles: overviewTris };
}

// A photogrammetric model's colours (texture or per-vertex) were taken in the site's own
// light: draw them as they are (unlit, MeshBasicMaterial, also the cheapest for software
// WebGL). Only a model without colours is lit (Lambert), or its shape would not show.
function siteMaterial(orig, geometry) {
  const colors = !!(geometry && geometry.getAttribute && geometry.getAttribute("color"));
  const map = orig && orig.map ? orig.map : null;
  if (colors || map) {
    return new THREE.MeshBasicMaterial({
      map, vertexColors: colors, color: orig && orig.color ? orig.color : 0xffffff, side: THREE.DoubleSide,
    });
  }
  return new THREE.MeshLambertMaterial({ color: orig && orig.color ? orig.color : 0x9aa0a6, side: THREE.DoubleSide });
}

async function loadSite() {
  let info;
  try {
    info = (await (await fetch("/api/site")).json()).site;
  } catch (e) {
    t3.siteError = fail("site description", e);
    return;
  }
  if (!info) { $("status3d").textContent = "no site model (--twin-site FILE)"; return; }
  $("status3d").textContent = `loading ${info.name} ...`;
  const material = (o) => siteMaterial(null, o);
  const onError = (e) => {
    t3.siteError = fail(`site model ${info.name} could not be drawn (the 2D map and the rest of the 3D view go on)`, e);
    $("status3d").textContent = "site failed";
    dirty = true;
  };
  const place = (obj) => {
    const g = new THREE.Group();
    g.add(obj);
    // model frame -> NED (the mission's site_transform, from the server) -> three.js
    const m = new THREE.Matrix4().set(...info.matrix_ned);
    g.matrixAutoUpdate = false;
    g.matrix.copy(NED_TO_THREE).multiply(m);
    scene.add(g);
    siteGroup = g;
    if (info.bbox_ned) floorDepth = Math.max(1, info.bbox_ned[1][2]);
    if (twin.static) { staticKey = null; }
    const c = countTriangles(g); // the whole model, before it is cut for speed
    const speed = splitLarge(g);
    t3.site = { ...info, loaded: true, drawnTriangles: c.triangles, drawnPoints: c.points, ...speed };
    $("status3d").textContent = `${info.name}: ${info.points ? c.points + " points" : c.triangles + " triangles"}`;
    dirty = true;
  };
  try {
    if (info.format === "glb" || info.format === "gltf") {
      new GLTFLoader().load(info.url, (gltf) => {
        gltf.scene.traverse((o) => {
          if (!o.isMesh || !o.material) return;
          o.material = Array.isArray(o.material) ? o.material.map((m) => siteMaterial(m, o.geometry)) : siteMaterial(o.material, o.geometry);
        });
        place(gltf.scene);
      }, undefined, onError);
    } else if (info.format === "ply") {
      new PLYLoader().load(info.url, (geo) => {
        const colors = !!geo.getAttribute("color");
        if (info.points || !geo.index) {
          place(new THREE.Points(geo, new THREE.PointsMaterial({ size: 0.05, vertexColors: colors, color: colors ? 0xffffff : 0x9aa0a6 })));
        } else {
          if (!colors && !geo.getAttribute("normal")) geo.computeVertexNormals();
          place(new THREE.Mesh(geo, material(geo)));
        }
      }, undefined, onError);
    } else if (info.format === "obj") {
      new OBJLoader().load(info.url, (obj) => {
        obj.traverse((o) => { if (o.isMesh) { o.geometry.computeVertexNormals(); o.material = material(o.geometry); } });
        place(obj);
      }, undefined, onError);
    } else onError(new Error(`unknown format ${info.format}`));
  } catch (e) { onError(e); }
}

// ---- each update ---------------------------------------------------------------------------
const twin = window.twin;
function update() {
  const st = twin.static, S = twin.lastState;
  if (!st || !S) return;
  if (!siteGroup) floorDepth = Math.max(3, (num(st.depth_m) ? st.depth_m : 0) + 3);
  const key = JSON.stringify([twin.epoch, st.workspace_ned, st.obstacles_ned, st.depth_m, floorDepth, !!siteGroup]);
  if (key !== staticKey) { buildStatic(st); staticKey = key; }
  const pose = S.pose;
  const depth = pose && num(pose.depth_m) ? pose.depth_m : num(st.depth_m) ? st.depth_m : 0;
  if (pose && pose.pos_ned) {
    const [n, e] = pose.pos_ned, h = num(pose.heading_rad) ? pose.heading_rad : 0;
    avatar.group.position.copy(toThree(n, e, depth));
    avatar.group.rotation.set(0, headingToYaw(h), 0);
    avatar.group.visible = true;
    avatar.pole.scale.y = Math.max(0.01, depth);
    t3.avatar = { n, e, d: depth, heading_rad: h };
  }
  if (twin.epoch !== trailEpoch) { trailCount = 0; trailEpoch = twin.epoch; }
  setPoints(trailLine, twin.trail, depth, trailCount);
  trailCount = twin.trail.length;
  setPoints(fixPts, twin.fixes.filter((f) => f[2]).slice(-4096), depth);
  setPoints(rejPts, twin.fixes.filter((f) => !f[2]), depth);
  const tw = S.twin || {};
  const alarm = !!tw.alarm;
  predLine.material.color.set(alarm ? 0xd32f2f : 0xe377c2);
  setPoints(predLine, tw.path_ned || [], depth);
  avatar.pole.material.color.set(alarm ? 0xd32f2f : 0x0d47a1);
  $("wrap3d").classList.toggle("alarm3d", alarm);
  const sonar = S.sonar || {};
  setPoints(sonarPts, sonar.returns_ned || [], depth);
  const mk = JSON.stringify([sonar.map_obstacles_ned, sonar.map_obstacle_radii_m]);
  if (mk !== mapKey) {
    mapKey = mk;
    mapGroup.clear();
    const mat = new THREE.MeshLambertMaterial({ color: 0xff9800, transparent: true, opacity: 0.45 });
    (sonar.map_obstacles_ned || []).forEach((c, i) => {
      const r = (sonar.map_obstacle_radii_m || [])[i];
      mapGroup.add(column(c[0], c[1], num(r) ? r : 0.3, 0, floorDepth, mat));
    });
  }
  t3.counts = {
    trail: trailLine.geometry.drawRange.count, prediction: predLine.geometry.drawRange.count,
    fixes: fixPts.geometry.drawRange.count, rejected: rejPts.geometry.drawRange.count,
    sonar: sonarPts.geometry.drawRange.count, map: mapGroup.children.length, alarm,
  };
  t3.updates = (t3.updates || 0) + 1;
  dirty = true;
}

function followCamera() {
  const a = t3.avatar;
  if (!a) return;
  const back = 3.0, up = 1.6, h = a.heading_rad;
  overview.position.copy(toThree(a.n - back * Math.cos(h), a.e - back * Math.sin(h), a.d - up));
  overview.lookAt(toThree(a.n + 2 * Math.cos(h), a.e + 2 * Math.sin(h), a.d));
}

// t3.continuous = true (benchmarks/twin3d_speed.py): draw at every animation frame, not only
// on a new state, to measure how many frames/s the page could draw
function frame() {
  requestAnimationFrame(frame);
  if (!dirty && !t3.continuous) return;
  dirty = false;
  const t0 = performance.now();
  if (t3.mode === "follow") followCamera();
  scene.background = new THREE.Color(0xe8eef3);
  scene.fog = null;
  renderer.render(scene, overview);
  // the virtual camera: under water, so fog and a water background
  scene.background = new THREE.Color(0x0b3d4f);
  scene.fog = new THREE.Fog(0x0b3d4f, 1.0, FOG_FAR_M);
  camRenderer.render(scene, vcam);
  const now = performance.now();
  t3.renderMs = now - t0;
  t3.frames += 1;
  arrivals.push(now);
  while (arrivals.length && now - arrivals[0] > 2000) arrivals.shift();
  t3.rate = arrivals.length / 2;
  $("rate3d").textContent = `${t3.rate.toFixed(1)} frames/s, ${t3.renderMs.toFixed(0)} ms`;
}

t3.setSiteVisible = (v) => { if (siteGroup) siteGroup.visible = !!v; dirty = true; };

// screen position of a NED point in the overview canvas (pixels; tests and tooling)
t3.project = (n, e, d) => {
  const v = toThree(n, e, d).project(overview);
  const c = renderer.domElement;
  return { x: ((v.x + 1) / 2) * c.width, y: ((1 - v.y) / 2) * c.height, visible: Math.abs(v.z) <= 1 };
};

if (init()) {
  window.addEventListener("twin:update", update);
  if (twin && twin.lastState) update();
  loadSite();
  requestAnimationFrame(frame);
}
