// Engine test page (tests/test_engine_threejs.py): a white sphere lit only by the light that
// `facelight convert` wrote, rendered by three.js into a float target and read back exactly.
// cases.json: {size, materials: [...], cases: [{name, threejs, webxr, arkit}]} (one converted frame each).
// Result (window.facelightResult): {revision, normals: base64 Float32 RGBA, renders: [{case, path, material, pixels}],
// xr: [{case, direction, color, intensity}]}.
import * as THREE from 'three';
import { XREstimatedLight } from 'three/addons/webxr/XREstimatedLight.js';

function b64(f32) {
  const u8 = new Uint8Array(f32.buffer, f32.byteOffset, f32.byteLength);
  let s = '';
  for (let i = 0; i < u8.length; i += 0x8000) s += String.fromCharCode.apply(null, u8.subarray(i, i + 0x8000));
  return btoa(s);
}

const MATERIALS = {
  // r170: exact; r187: darker by the 4 % specular layer's energy (see convert.py)
  standard: () => new THREE.MeshStandardMaterial({ color: 0xffffff, roughness: 1, metalness: 0 }),
  lambert: () => new THREE.MeshLambertMaterial({ color: 0xffffff }),
  physical_spec0: () => new THREE.MeshPhysicalMaterial({ color: 0xffffff, roughness: 1, metalness: 0, specularIntensity: 0 }),
};

// the three.js snippet of the README: a frame of `facelight convert --to threejs` -> a LightProbe
function probeFromThreejs(frame) {
  return new THREE.LightProbe(new THREE.SphericalHarmonics3().fromArray(frame.coefficients.flat()), frame.intensity);
}

// ARKit / SceneKit: 27 floats in R, G, B planes (r0..r8, g0..g8, b0..b8); de-interleaved into three's triplets
// under the assumptions stated in convert.py (same basis and order as three.js, radiance for albedo / pi shading)
function probeFromArkitPlanes(planes) {
  const sh = new THREE.SphericalHarmonics3();
  for (let k = 0; k < 9; k++) sh.coefficients[k].set(planes[k], planes[9 + k], planes[18 + k]);
  return new THREE.LightProbe(sh, 1);
}

// WebXR through three's own XREstimatedLight code: a stand-in XR session whose frame returns the converted
// XRLightEstimate; three's SessionLightProbe copies it into its LightProbe (sh.fromArray) and DirectionalLight.
function probeThroughXREstimatedLight(estimate) {
  return new Promise((resolve, reject) => {
    const xrProbe = { addEventListener() {} };
    let asked = false;
    const session = {
      preferredReflectionFormat: 'srgba8',
      requestLightProbe: async () => xrProbe,
      requestAnimationFrame(cb) {
        if (!asked) { asked = true; setTimeout(() => cb(0, frame), 0); }
        return 1;
      },
    };
    const frame = { session, getLightEstimate: (p) => (p === xrProbe ? estimate : null) };
    // XREstimatedLight only uses renderer.xr (events + getSession) when environment estimation is off;
    // the scene is then rendered with the real WebGLRenderer
    const xr = Object.assign(new THREE.EventDispatcher(), { getSession: () => session });
    const xrLight = new XREstimatedLight({ xr }, false);
    xrLight.addEventListener('estimationstart', () => resolve(xrLight));
    xr.dispatchEvent({ type: 'sessionstart' });
    setTimeout(() => reject(new Error('XREstimatedLight never started estimation')), 5000);
  });
}

async function main() {
  const spec = await (await fetch('cases.json')).json();
  const N = spec.size;
  const renderer = new THREE.WebGLRenderer({ antialias: false });
  renderer.setSize(N, N, false);
  renderer.toneMapping = THREE.NoToneMapping;
  renderer.outputColorSpace = THREE.LinearSRGBColorSpace;
  document.body.appendChild(renderer.domElement);
  const target = new THREE.WebGLRenderTarget(N, N, { type: THREE.FloatType, format: THREE.RGBAFormat });
  // identity rotation: looks down -z with x right, y up = facelight's camera frame (CONVENTIONS.md)
  const camera = new THREE.OrthographicCamera(-1.02, 1.02, 1.02, -1.02, 0.1, 10);
  camera.position.set(0, 0, 3);
  const geometry = new THREE.SphereGeometry(1, 192, 96);
  const pixels = new Float32Array(N * N * 4);

  function render(material, ...lights) {
    const scene = new THREE.Scene();
    scene.add(new THREE.Mesh(geometry, material));
    for (const l of lights) scene.add(l);
    renderer.setRenderTarget(target);
    renderer.setClearColor(0x000000, 0);
    renderer.clear();
    renderer.render(scene, camera);
    renderer.readRenderTargetPixels(target, 0, 0, N, N, pixels);
    renderer.setRenderTarget(null);
    material.dispose();
    return b64(pixels);
  }

  // the normals three.js shades with (view space = world here), packed 0.5 n + 0.5
  const out = { revision: THREE.REVISION, normals: render(new THREE.MeshNormalMaterial()), renders: [], xr: [] };
  for (const c of spec.cases) {
    for (const m of spec.materials) {
      out.renders.push({ case: c.name, path: 'threejs', material: m, pixels: render(MATERIALS[m](), probeFromThreejs(c.threejs)) });
    }
    if (c.arkit) {
      out.renders.push({ case: c.name, path: 'arkit', material: spec.materials[0],
        pixels: render(MATERIALS[spec.materials[0]](), probeFromArkitPlanes(c.arkit.sphericalHarmonicsCoefficients)) });
    }
    if (c.webxr) {
      const w = c.webxr;
      const estimate = {
        sphericalHarmonicsCoefficients: new Float32Array(w.sphericalHarmonicsCoefficients),
        primaryLightDirection: new DOMPointReadOnly(w.primaryLightDirection.x, w.primaryLightDirection.y, w.primaryLightDirection.z, 0),
        primaryLightIntensity: new DOMPointReadOnly(w.primaryLightIntensity.x, w.primaryLightIntensity.y, w.primaryLightIntensity.z, 1),
      };
      const xrLight = await probeThroughXREstimatedLight(estimate);
      const dl = xrLight.directionalLight;
      out.xr.push({ case: c.name, direction: dl.position.toArray(), color: dl.color.toArray(), intensity: dl.intensity,
        probeIntensity: xrLight.lightProbe.intensity });
      dl.visible = false; // compare the probe alone (three adds the primary light on top of it)
      out.renders.push({ case: c.name, path: 'webxr', material: spec.materials[0],
        pixels: render(MATERIALS[spec.materials[0]](), xrLight) });
      xrLight.dispose();
    }
  }
  window.facelightResult = out;
}

main().catch((e) => { window.facelightResult = { error: String(e && e.stack || e) }; })
  .finally(() => { window.facelightDone = true; });
