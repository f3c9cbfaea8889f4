// The endo-edge live viewer: one WebSocket to the appliance (docs/viewer.md), the map's chunks
// as GLB through three.js's GLTFLoader, the camera's trajectory and frustum, the newest
// keyframe and the status. The scene is kept when the connection drops; the page reconnects
// and the appliance sends its whole current map again, and chunks it no longer holds go.
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';

const $ = (id) => document.getElementById(id);
const canvas = $('view');
// Multisampling costs a software renderer (no GPU: SwiftShader, llvmpipe) several times the
// drawing itself; such a page draws without it.
function softwareRenderer() {
  const gl = document.createElement('canvas').getContext('webgl2') || document.createElement('canvas').getContext('webgl');
  if (!gl) return false;
  const info = gl.getExtension('WEBGL_debug_renderer_info');
  const name = String(gl.getParameter(info ? info.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
  const lose = gl.getExtension('WEBGL_lose_context');
  if (lose) lose.loseContext();
  return /swiftshader|llvmpipe|software/i.test(name);
}
const software = softwareRenderer();
const renderer = new THREE.WebGLRenderer({ canvas, antialias: !software });
renderer.setPixelRatio(software ? 1 : Math.min(window.devicePixelRatio, 2));
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x0d1117);
const view = new THREE.PerspectiveCamera(50, 1, 0.0005, 20);
view.position.set(0.15, 0.1, 0.15);
const controls = new OrbitControls(view, canvas);
controls.enableDamping = false;
controls.screenSpacePanning = true;

// Poses are millimetres in the camera convention (x right, y down, z forward); the chunks'
// GLB carries the same conversion to glTF's metres, y up (a half turn about x).
const world = new THREE.Group();
world.quaternion.set(1, 0, 0, 0);
world.scale.setScalar(0.001);
scene.add(world);

const TRAJ_MAX = 1 << 16;
const trajPositions = new Float32Array(TRAJ_MAX * 3);
const trajGeometry = new THREE.BufferGeometry();
trajGeometry.setAttribute('position', new THREE.BufferAttribute(trajPositions, 3));
trajGeometry.setDrawRange(0, 0);
const trajectory = new THREE.Line(trajGeometry, new THREE.LineBasicMaterial({ color: 0x58a6ff }));
trajectory.frustumCulled = false;
world.add(trajectory);
let trajCount = 0;

function frustumGeometry(cam) {
  // A pyramid 8 mm deep from the optical centre through the image corners.
  const d = 8;
  const c = cam || { fx: 500, fy: 500, cx: 320, cy: 240, width: 640, height: 480 };
  const corner = (u, v) => [((u - c.cx) / c.fx) * d, ((v - c.cy) / c.fy) * d, d];
  const k = [corner(0, 0), corner(c.width, 0), corner(c.width, c.height), corner(0, c.height)];
  const pts = [];
  for (let i = 0; i < 4; i++) {
    pts.push(0, 0, 0, ...k[i]);
    pts.push(...k[i], ...k[(i + 1) % 4]);
  }
  const g = new THREE.BufferGeometry();
  g.setAttribute('position', new THREE.Float32BufferAttribute(pts, 3));
  return g;
}
const frustum = new THREE.LineSegments(frustumGeometry(null), new THREE.LineBasicMaterial({ color: 0xf0883e }));
frustum.visible = false;
world.add(frustum);

const loader = new GLTFLoader();
const chunks = new Map(); // id -> { object, version, box }
const latencies = []; // keyframe capture -> drawn, ms
const arrivals = []; // keyframe capture -> the chunk's message arrived, ms
const state = {
  connected: false, hello: null, status: null, follow: false, autoFit: true,
  firstMeshMs: null, fullMapMs: null, mapExpected: null,
  messages: 0, chunkMessages: 0, drawnChunks: 0, renders: 0, lastPose: null, keyframes: 0, closeReason: null,
};
let dirty = true;
// Poses alone redraw at most 10 times a second (twice a second when the page renders in
// software, where each redraw costs the machine tens of milliseconds of CPU: on the appliance's
// own cores that would be taken from the pipeline). Chunks, the view and resizes redraw at once.
const POSE_REDRAW_MS = software ? 500 : 100;
let poseDirty = false;
let lastDraw = 0;
let pendingDrawn = []; // t_capture_unix_ns of chunks added since the last frame

function disposeObject(o) {
  o.traverse((n) => {
    if (n.geometry) n.geometry.dispose();
    if (n.material) {
      (Array.isArray(n.material) ? n.material : [n.material]).forEach((m) => {
        if (m.map) m.map.dispose();
        m.dispose();
      });
    }
  });
}

function unlit(root) {
  // The vertex colours (or a texture) are what the endoscope saw: show them as they are.
  root.traverse((n) => {
    if (n.isMesh) {
      const old = n.material;
      n.material = new THREE.MeshBasicMaterial({
        map: old.map || null, vertexColors: !old.map && !!n.geometry.attributes.color, side: THREE.DoubleSide,
      });
      old.dispose();
    }
  });
}

function mapBox() {
  const box = new THREE.Box3();
  for (const c of chunks.values()) box.union(c.box);
  return box;
}

function fit() {
  const box = mapBox();
  if (box.isEmpty()) return;
  const centre = box.getCenter(new THREE.Vector3());
  const size = box.getSize(new THREE.Vector3()).length();
  const dir = new THREE.Vector3(0.6, 0.5, 0.8).normalize();
  view.position.copy(centre).addScaledVector(dir, Math.max(size * 1.1, 0.02));
  controls.target.copy(centre);
  view.near = Math.max(size / 1000, 0.0001);
  view.far = size * 20 + 1;
  view.updateProjectionMatrix();
  controls.update();
  dirty = true;
}

function removeChunk(id) {
  const c = chunks.get(id);
  if (!c) return;
  scene.remove(c.object);
  disposeObject(c.object);
  chunks.delete(id);
  dirty = true;
}

function onChunk(h, glb) {
  state.chunkMessages++;
  if (!h.snapshot) {
    arrivals.push(Date.now() - h.t_capture_unix_ns / 1e6);
    if (arrivals.length > 100000) arrivals.shift();
  }
  const known = chunks.get(h.id);
  if (known && known.version >= h.version) return;
  loader.parse(glb, '', (gltf) => {
    const cur = chunks.get(h.id);
    // Parsing is asynchronous: never let an older version replace a newer one.
    if (cur && cur.version >= h.version) { disposeObject(gltf.scene); return; }
    if (cur) { scene.remove(cur.object); disposeObject(cur.object); }
    unlit(gltf.scene);
    scene.add(gltf.scene);
    gltf.scene.updateMatrixWorld(true);
    const box = new THREE.Box3().setFromObject(gltf.scene);
    chunks.set(h.id, { object: gltf.scene, version: h.version, box });
    // Chunks of the map as it was when the page joined are old news: only changes that
    // happened while watching say how long a keyframe takes to reach the screen.
    if (!h.snapshot) pendingDrawn.push(h.t_capture_unix_ns);
    state.drawnChunks++;
    if (state.autoFit && !state.follow) fit();
    dirty = true;
  }, (err) => console.error('chunk', h.id, err));
}

function onPoses(list) {
  for (const p of list) {
    if (p.p && trajCount < TRAJ_MAX) {
      trajPositions.set(p.p, trajCount * 3);
      trajCount++;
    }
    state.lastPose = p;
  }
  trajGeometry.setDrawRange(0, trajCount);
  trajGeometry.attributes.position.needsUpdate = true;
  trajGeometry.computeBoundingSphere();
  const p = state.lastPose;
  if (p && p.p) {
    frustum.visible = true;
    frustum.position.set(p.p[0], p.p[1], p.p[2]);
    frustum.quaternion.set(p.q[0], p.q[1], p.q[2], p.q[3]);
    if (state.follow) {
      frustum.updateMatrixWorld(true);
      const at = new THREE.Vector3(0, 0, 0).applyMatrix4(frustum.matrixWorld);
      const ahead = new THREE.Vector3(0, 0, 30).applyMatrix4(frustum.matrixWorld);
      const behind = new THREE.Vector3(0, -15, -40).applyMatrix4(frustum.matrixWorld);
      view.position.copy(behind);
      controls.target.copy(ahead.lerp(at, 0.3));
      controls.update();
    }
  } else if (p) {
    frustum.visible = false;
  }
  if (state.follow) dirty = true; else poseDirty = true;
}

function setTrajectory(points) {
  trajCount = 0;
  for (const pt of points || []) {
    if (trajCount >= TRAJ_MAX) break;
    trajPositions.set(pt, trajCount * 3);
    trajCount++;
  }
  trajGeometry.setDrawRange(0, trajCount);
  trajGeometry.attributes.position.needsUpdate = true;
  trajGeometry.computeBoundingSphere();
}

let kfUrl = null;
function onKeyframe(h, jpeg) {
  state.keyframes++;
  const url = URL.createObjectURL(new Blob([jpeg], { type: 'image/jpeg' }));
  const img = $('kf-img');
  img.onload = () => { if (kfUrl) URL.revokeObjectURL(kfUrl); kfUrl = url; };
  img.src = url;
  $('kf-label').textContent = `keyframe ${h.id} · frame ${h.seq} · ${h.width}×${h.height}`;
}

const fmt = (v, d = 1) => (typeof v === 'number' && isFinite(v) ? v.toFixed(d) : '–');
function onStatus(s) {
  state.status = s;
  const st = (s.tracking && s.tracking.state) || s.state || '–';
  const stateEl = $('s-state');
  stateEl.textContent = st;
  stateEl.className = st === 'tracking' ? 'ok' : st === 'starting' ? 'warn' : 'bad';
  $('s-fps').textContent = `${fmt(s.fps)} fps`;
  const l = s.latency_ms || {};
  $('s-latency').textContent = `${fmt(l.capture_to_end_p50)} / ${fmt(l.capture_to_end_p99)} ms (p50 / p99)`;
  const drops = s.drops ? s.drops.total : undefined;
  $('s-drops').textContent = drops === undefined ? '–' : `${drops} frames`;
  $('s-drops').className = drops ? 'warn' : '';
  const enhName = l.stages && Object.keys(l.stages).find((k) => k.startsWith('enhance'));
  const enh = enhName && l.stages[enhName];
  // OmDF-SR on keyframes runs beside the mapper, not as a stage: its own counters.
  const r = s.enhancer;
  $('s-enhancer').textContent = r
    ? `omdf-sr · ${r.refined} of ${r.queued} keyframes (${r.skipped} skipped) · last ${fmt(r.last_ms, 0)} ms`
    : enh
      ? `${enhName.replace(/^enhance-?/, '') || 'on'} · ${fmt(enh.stage_p50_ms)} / ${fmt(enh.stage_p99_ms)} ms`
      : 'off';
  const m = s.map;
  $('s-map').textContent = m ? `${m.chunks} chunks, ${m.fused} keyframes fused` : 'off';
  const v = s.viewer;
  $('s-clients').textContent = v ? `${v.clients} connected` : '–';
  if (s.device) $('device').textContent = s.device;
}

function updateBounds() {
  const box = mapBox();
  if (box.isEmpty()) { $('s-bounds').textContent = '–'; return; }
  const size = box.getSize(new THREE.Vector3()).multiplyScalar(1000);
  $('s-bounds').textContent = `${size.x.toFixed(0)} × ${size.y.toFixed(0)} × ${size.z.toFixed(0)} mm`;
}

function onMap(ids) {
  const keep = new Set(ids);
  for (const id of [...chunks.keys()]) if (!keep.has(id)) removeChunk(id);
  state.mapExpected = keep;
}

function handle(ev) {
  state.messages++;
  if (typeof ev.data === 'string') {
    const m = JSON.parse(ev.data);
    switch (m.type) {
      case 'hello':
        state.hello = m;
        $('device').textContent = m.device;
        frustum.geometry.dispose();
        frustum.geometry = frustumGeometry(m.camera);
        setTrajectory(m.trajectory);
        break;
      case 'map': onMap(m.chunks); break;
      case 'poses': onPoses(m.poses); break;
      case 'remove': removeChunk(m.id); break;
      case 'status': onStatus(m.status); break;
      default: break;
    }
    return;
  }
  const buf = ev.data;
  const n = new DataView(buf).getUint32(0, true);
  const h = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, n)));
  const payload = buf.slice(4 + n);
  if (h.type === 'chunk') onChunk(h, payload);
  else if (h.type === 'keyframe') onKeyframe(h, payload);
}

let retry = 500;
function connect() {
  const url = `${location.protocol === 'https:' ? 'wss' : 'ws'}://${location.host}/ws`;
  const ws = new WebSocket(url);
  ws.binaryType = 'arraybuffer';
  ws.onopen = () => {
    state.connected = true;
    retry = 500;
    const c = $('conn');
    c.textContent = 'live';
    c.className = 'card ok';
  };
  ws.onmessage = handle;
  ws.onclose = (ev) => {
    const was = state.connected;
    state.connected = false;
    if (was) state.closeReason = ev.reason || 'disconnected';
    const c = $('conn');
    c.textContent = `${state.closeReason || 'cannot reach the appliance'} · showing the last map · reconnecting…`;
    c.className = 'card bad';
    setTimeout(connect, retry);
    retry = Math.min(retry * 2, 5000);
  };
}

function resize() {
  const w = canvas.clientWidth, h = canvas.clientHeight;
  if (canvas.width !== Math.floor(w * renderer.getPixelRatio()) || canvas.height !== Math.floor(h * renderer.getPixelRatio())) {
    renderer.setSize(w, h, false);
    view.aspect = w / Math.max(h, 1);
    view.updateProjectionMatrix();
    dirty = true;
  }
}

function frame() {
  requestAnimationFrame(frame);
  resize();
  const now = performance.now();
  if (poseDirty && now - lastDraw >= POSE_REDRAW_MS) dirty = true;
  if (!dirty) return;
  dirty = false;
  poseDirty = false;
  lastDraw = now;
  renderer.render(scene, view);
  state.renders++;
  // Milliseconds since the page's navigation started (what a person waits).
  if (state.drawnChunks && state.firstMeshMs === null) state.firstMeshMs = performance.now();
  if (pendingDrawn.length) {
    const now = Date.now();
    for (const t of pendingDrawn) {
      latencies.push(now - t / 1e6);
      if (latencies.length > 100000) latencies.shift();
    }
    pendingDrawn = [];
  }
  updateBounds();
  if (state.fullMapMs === null && state.mapExpected && state.mapExpected.size > 0
      && [...state.mapExpected].every((id) => chunks.has(id))) {
    state.fullMapMs = performance.now();
  }
}

controls.addEventListener('start', () => { state.autoFit = false; });
controls.addEventListener('change', () => { dirty = true; });
$('follow').onclick = () => {
  state.follow = !state.follow;
  $('follow').setAttribute('aria-pressed', String(state.follow));
  if (!state.follow) fit();
};
$('reset').onclick = () => {
  state.follow = false;
  state.autoFit = true;
  $('follow').setAttribute('aria-pressed', 'false');
  fit();
};
window.addEventListener('resize', () => { dirty = true; });

// What a test (or a curious person at the console) can read back.
window.endoViewer = {
  chunkCount: () => chunks.size,
  chunkIds: () => [...chunks.keys()].sort(),
  latencies: () => latencies.slice(),
  arrivals: () => arrivals.slice(),
  state: () => ({
    connected: state.connected, firstMeshMs: state.firstMeshMs, fullMapMs: state.fullMapMs,
    messages: state.messages, chunkMessages: state.chunkMessages, keyframes: state.keyframes,
    trajectory: trajCount, software, status: state.status, closeReason: state.closeReason, drawnChunks: state.drawnChunks,
    renders: state.renders,
  }),
};

frame();
connect();
