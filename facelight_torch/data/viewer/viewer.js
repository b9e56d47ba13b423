// facelight view: the video beside a three.js scene lit per frame with facelight's light.
// light.json = `facelight convert --to threejs` output; frames.json = per-frame confidence, pose, facelight's own
// direction / intensity; object.json = the virtual object (head frame, mm).  No network.
import * as THREE from 'three';

const C1 = 0.488603; // three's band-1 basis constant (SphericalHarmonics3.getBasisAt)

const [light, meta, object] = await Promise.all(
  ['light.json', 'frames.json', 'object.json'].map((f) => fetch(f).then((r) => r.json())));
document.getElementById('source').textContent = meta.source;

const canvas = document.getElementById('scene');
const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
renderer.toneMapping = THREE.NoToneMapping;
renderer.outputColorSpace = THREE.SRGBColorSpace;
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x303134);
// facelight's camera frame (x right, y up, z toward the camera) = three's world for a camera without rotation
const camera = new THREE.PerspectiveCamera(30, 4 / 3, 0.1, 50);
camera.position.set(0, 0, 9);

const probe = new THREE.LightProbe();
const sun = new THREE.DirectionalLight(0xffffff, 0);
scene.add(probe, sun, sun.target);

const sphere = new THREE.SphereGeometry(0.8, 96, 48);
const diffuse = new THREE.Mesh(sphere, new THREE.MeshLambertMaterial({ color: 0xffffff }));
diffuse.position.set(-1.9, 0, 0);
const glossy = new THREE.Mesh(sphere, new THREE.MeshStandardMaterial({ color: 0xffffff, roughness: 0.2, metalness: 0 }));
glossy.position.set(1.9, 0, 0);
scene.add(diffuse, glossy);

// the virtual object, centred and scaled, turned by the frame's head pose (head -> camera rotation)
const geo = new THREE.BufferGeometry();
geo.setAttribute('position', new THREE.Float32BufferAttribute(object.vertices, 3));
geo.setAttribute('normal', new THREE.Float32BufferAttribute(object.normals, 3));
geo.setAttribute('color', new THREE.Float32BufferAttribute(object.albedo, 3));
geo.setIndex(object.faces);
geo.computeBoundingSphere();
const c = geo.boundingSphere.center;
geo.translate(-c.x, -c.y, -c.z);
const pivot = new THREE.Group();
const mesh = new THREE.Mesh(geo, new THREE.MeshLambertMaterial({ vertexColors: true }));
mesh.scale.setScalar(0.75 / geo.boundingSphere.radius);
pivot.add(mesh);
scene.add(pivot);

function resize() {
  const w = canvas.clientWidth, h = canvas.clientHeight;
  if (canvas.width !== Math.round(w * devicePixelRatio) || canvas.height !== Math.round(h * devicePixelRatio)) {
    renderer.setPixelRatio(devicePixelRatio);
    renderer.setSize(w, h, false);
    camera.aspect = w / h;
    camera.updateProjectionMatrix();
  }
}

const frames = light.frames;
const times = frames.map((f, i) => (f.t ?? i / meta.fps));
const basis = new Array(9).fill(0);
const dirV = new THREE.Vector3();
const useDirectional = document.getElementById('directional');

// the frame shown at media time t: the last one with times[i] <= t (+ half a frame)
function frameAt(t) {
  let lo = 0, hi = times.length - 1;
  const tt = t + 0.5 / meta.fps;
  if (tt < times[0]) return 0;
  while (lo < hi) { const mid = (lo + hi + 1) >> 1; if (times[mid] <= tt) lo = mid; else hi = mid - 1; }
  return lo;
}

function applyLight(f) {
  if (!f.light) { probe.intensity = 0; sun.intensity = 0; return; }
  // the README snippet: the converted frame -> the LightProbe
  probe.sh.fromArray(f.coefficients.flat());
  probe.intensity = f.intensity;
  sun.intensity = 0;
  if (useDirectional.checked && meta.directional) {
    // split the dominant direction off as a DirectionalLight: per channel the strength s_c of a delta light with
    // the same band-1 part along d, removed from the probe (a pure ambient + delta light leaves only ambient)
    const d = dirV.fromArray(f.primaryLightDirection).normalize();
    THREE.SphericalHarmonics3.getBasisAt(d, basis);
    const s = [0, 1, 2].map((ch) => Math.max(0, (f.coefficients[3][ch] * d.x + f.coefficients[1][ch] * d.y
      + f.coefficients[2][ch] * d.z) / C1));
    const peak = Math.max(s[0], s[1], s[2]);
    if (peak > 0) {
      for (let k = 0; k < 9; k++) {
        probe.sh.coefficients[k].x -= s[0] * basis[k];
        probe.sh.coefficients[k].y -= s[1] * basis[k];
        probe.sh.coefficients[k].z -= s[2] * basis[k];
      }
      // three's Lambert: color * intensity * max(n.l, 0) * albedo / pi; the coefficients already carry pi
      sun.color.setRGB(s[0] / peak, s[1] / peak, s[2] / peak, THREE.LinearSRGBColorSpace);
      sun.intensity = peak;
      sun.position.copy(d).multiplyScalar(5);
    }
  }
}

function fmt(v) { return v.map((x) => (x >= 0 ? ' ' : '') + x.toFixed(3)).join(' '); }
const info = document.getElementById('info');
let shown = -1;

function show(t) {
  const i = frameAt(t);
  const f = frames[i], m = meta.frames[i];
  applyLight(f);
  if (m.rotation) {
    const R = m.rotation;
    pivot.matrix.set(R[0][0], R[0][1], R[0][2], 0, R[1][0], R[1][1], R[1][2], 0, R[2][0], R[2][1], R[2][2], 0, 0, 0, 0, 1);
    pivot.matrixAutoUpdate = false;
    pivot.matrixWorldNeedsUpdate = true;
  }
  resize();
  renderer.render(scene, camera);
  if (i !== shown) {
    shown = i;
    const az = m.direction ? Math.atan2(-m.direction[0], m.direction[2]) * 180 / Math.PI : null;
    const el = m.direction ? Math.asin(Math.max(-1, Math.min(1, m.direction[1]))) * 180 / Math.PI : null;
    info.textContent = `frame ${f.frame}  t ${times[i].toFixed(3)} s${m.held ? '  (held)' : ''}${f.face ? '' : '  no face'}\n`
      + (m.direction ? `direction  ${fmt(m.direction)}  az ${az.toFixed(1)} el ${el.toFixed(1)} deg\n`
        + `intensity   ${m.intensity.toFixed(3)}\nconfidence  ${(m.confidence ?? 0).toFixed(3)}`
        : 'no light in this frame');
  }
  window.facelightState = { frame: f.frame, time: t, light: f.light, direction: m.direction,
    intensity: m.intensity, confidence: m.confidence, directional: sun.intensity > 0 };
}

const video = document.getElementById('video');
useDirectional.addEventListener('change', () => { shown = -1; show(video.currentTime); });
const played = []; // (media time, frame shown) while playing: read by the test (?play=S)
if ('requestVideoFrameCallback' in video) {
  const onFrame = (now, md) => {
    show(md.mediaTime);
    if (played.length < 1000) played.push([md.mediaTime, window.facelightState.frame]);
    video.requestVideoFrameCallback(onFrame);
  };
  video.requestVideoFrameCallback(onFrame);
}
video.addEventListener('seeked', () => show(video.currentTime));
video.addEventListener('timeupdate', () => show(video.currentTime));
window.addEventListener('resize', () => show(video.currentTime));
show(0);

// for tests and `facelight view --screenshot`: seek to a time and wait for the frame to be shown
window.facelightSeek = (t) => new Promise((resolve) => {
  video.pause();
  const done = () => { show(video.currentTime); resolve(window.facelightState); };
  if (Math.abs(video.currentTime - t) < 1e-6 && video.readyState >= 2) { done(); return; }
  video.addEventListener('seeked', done, { once: true });
  video.currentTime = t;
});
window.facelightVideoReady = new Promise((resolve) => {
  if (video.readyState >= 2) resolve(true);
  else { video.addEventListener('loadeddata', () => resolve(true), { once: true });
    video.addEventListener('error', () => resolve(false), { once: true }); }
});
// grey levels of the rendered diffuse sphere at 0.6 r left / right / above / below its centre (0..255)
function sphereSamples() {
  const gl = renderer.getContext();
  const px = new Uint8Array(4);
  const out = {};
  for (const [name, dx, dy] of [['left', -0.6, 0], ['right', 0.6, 0], ['top', 0, 0.6], ['bottom', 0, -0.6]]) {
    const p = diffuse.position.clone().add(new THREE.Vector3(dx * 0.8, dy * 0.8, 0.4)).project(camera);
    const x = Math.round((p.x + 1) / 2 * gl.drawingBufferWidth), y = Math.round((p.y + 1) / 2 * gl.drawingBufferHeight);
    gl.readPixels(x, y, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, px);
    out[name] = (px[0] + px[1] + px[2]) / 3;
  }
  return out;
}

const q = new URLSearchParams(location.search);
if (q.has('play')) {
  const ok = await window.facelightVideoReady;
  if (ok) {
    video.loop = false;
    await video.play().catch(() => {});
    await new Promise((r) => setTimeout(r, 1000 * parseFloat(q.get('play'))));
    video.pause();
  }
  window.facelightResult = { played, videoOk: ok };
  window.facelightDone = true;
} else if (q.has('t')) {
  // no native controls in a seek-and-capture page: Chromium draws its loading spinner over the video after a seek
  // and fades it out on its own clock (still visible 0.6 s after 'seeked' in a screenshot)
  video.controls = false;
  const ok = await window.facelightVideoReady;
  const state = ok ? await window.facelightSeek(parseFloat(q.get('t'))) : window.facelightState;
  await new Promise((r) => requestAnimationFrame(() => requestAnimationFrame(r))); // let the frame paint
  if (q.has('probeOnly')) { useDirectional.checked = false; show(video.currentTime); }
  window.facelightResult = { ...window.facelightState, samples: sphereSamples(), videoOk: ok, videoError: video.error ? video.error.code : null,
    readyState: video.readyState, revision: THREE.REVISION };
  window.facelightDone = true;
}
