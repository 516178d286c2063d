// The page of `omnisplat view`: the trained splat (Spark on three.js), and
// the layers the server derived from the run (init clouds, camera frusta,
// the LiDAR trajectory), all in the splat's frame (the COLMAP model's:
// x right, y down, z forward for a camera at identity).
//
// The server describes the scene in /api/scene.json. The page tells the
// server what happened (loaded, first frame, errors) through
// /api/report, so a headless browser test, or the terminal, can see it;
// opened with ?wait the page also requests /api/wait, which the server
// answers only once this page has reported its first frame or an error:
// that request holds the window's load event, and with it headless
// Chromium's --screenshot, until there is something to see.
//
// A model file that is not a 3DGS splat: the scene has no splat and an
// error, which the server has already written into the page (escaped, in
// #model-error, so it shows even without this script). The page then
// fetches no model and draws the run's other layers, if any; with none it
// makes no canvas at all and reports "no-model" (which also ends a wait).

import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { SparkControls, SparkRenderer, SplatMesh } from "@sparkjsdev/spark";

const params = new URLSearchParams(location.search);
const session = Math.random().toString(36).slice(2, 12);
const errorsBox = document.getElementById("errors");
const statusLine = document.getElementById("status");

function report(event, detail = "") {
  const q = new URLSearchParams({ session, event, detail: String(detail).slice(0, 400) });
  fetch(`/api/report?${q}`, { cache: "no-store" }).catch(() => {});
}

let failed = false;
function fail(message) {
  failed = true;
  const line = document.createElement("div");
  line.textContent = message;
  errorsBox.appendChild(line);
  errorsBox.hidden = false;
  document.body.dataset.status = "error";
  report("error", message);
}

// Errors from anywhere on the page (ours, three.js's shader logs, Spark's
// workers) reach the server.
const consoleError = console.error.bind(console);
console.error = (...args) => {
  consoleError(...args);
  fail(args.map(String).join(" "));
};
window.addEventListener("error", (e) => fail(e.message || String(e.error)));
window.addEventListener("unhandledrejection", (e) => fail(`unhandled: ${e.reason}`));

if (params.has("wait")) {
  const hold = new Image();
  hold.hidden = true;
  hold.src = `/api/wait?session=${session}`;
  document.body.appendChild(hold);
}

function setStatus(text) {
  statusLine.textContent = text;
}

// The model frame to three.js's: the scene's up (from the cameras, else
// the model's -y) becomes +Y, so orbiting keeps the horizon level.
function rootRotation(up) {
  return new THREE.Quaternion().setFromUnitVectors(
    new THREE.Vector3(...up).normalize(),
    new THREE.Vector3(0, 1, 0),
  );
}

// An OpenCV camera (looks along +z, y down) as a three.js camera (looks
// along -z, y up): the same rotation after a half turn about x.
const OPENCV_TO_GL = new THREE.Quaternion().setFromAxisAngle(new THREE.Vector3(1, 0, 0), Math.PI);

function frustaLines(cameras, depth) {
  const pos = [];
  for (const c of cameras) {
    const q = new THREE.Quaternion(...c.rotation_xyzw);
    const o = new THREE.Vector3(...c.position);
    const corner = (u, v) =>
      new THREE.Vector3(((u - c.cx) / c.fx) * depth, ((v - c.cy) / c.fy) * depth, depth)
        .applyQuaternion(q)
        .add(o);
    const k = [corner(0, 0), corner(c.width, 0), corner(c.width, c.height), corner(0, c.height)];
    for (let i = 0; i < 4; i++) {
      pos.push(...o.toArray(), ...k[i].toArray());
      pos.push(...k[i].toArray(), ...k[(i + 1) % 4].toArray());
    }
    // A tick on the top edge says which way is up in the image.
    const top = k[0].clone().lerp(k[1], 0.5);
    pos.push(...top.toArray(), ...top.clone().lerp(o, -0.15).toArray());
  }
  const g = new THREE.BufferGeometry();
  g.setAttribute("position", new THREE.Float32BufferAttribute(pos, 3));
  return new THREE.LineSegments(g, new THREE.LineBasicMaterial({ color: 0xffa040 }));
}

function polyline(points, color) {
  const g = new THREE.BufferGeometry();
  g.setAttribute("position", new THREE.Float32BufferAttribute(points.flat(), 3));
  return new THREE.Line(g, new THREE.LineBasicMaterial({ color }));
}

// An init cloud as coloured points: its Gaussians start at opacity 0.1,
// which as splats would be a faint haze; as points they show where the
// training started from. Spark parses the PLY; the splats are then freed.
async function initPoints(url) {
  const mesh = new SplatMesh({ url });
  await mesh.initialized;
  const n = mesh.numSplats;
  const pos = new Float32Array(3 * n);
  const col = new Float32Array(3 * n);
  mesh.forEachSplat((i, center, _scales, _quat, _opacity, color) => {
    pos.set([center.x, center.y, center.z], 3 * i);
    col.set([color.r, color.g, color.b], 3 * i);
  });
  mesh.dispose();
  const g = new THREE.BufferGeometry();
  g.setAttribute("position", new THREE.BufferAttribute(pos, 3));
  g.setAttribute("color", new THREE.BufferAttribute(col, 3));
  const m = new THREE.PointsMaterial({ size: 3, sizeAttenuation: false, vertexColors: true });
  return new THREE.Points(g, m);
}

function toggle(panel, label, checked, onChange) {
  const row = document.createElement("label");
  const box = document.createElement("input");
  box.type = "checkbox";
  box.checked = checked;
  box.addEventListener("change", () => onChange(box.checked));
  row.append(box, ` ${label}`);
  panel.appendChild(row);
  if (checked) onChange(true);
  return box;
}

async function main() {
  const response = await fetch("/api/scene.json", { cache: "no-store" });
  if (!response.ok) throw new Error(`/api/scene.json: HTTP ${response.status}`);
  const scene = await response.json();
  document.title = `omnisplat view: ${scene.title}`;
  document.getElementById("title").textContent = scene.title;
  for (const note of scene.notes) {
    const line = document.createElement("div");
    line.textContent = note;
    document.getElementById("notes").appendChild(line);
  }
  const otherLayers =
    scene.init_clouds.length > 0 || scene.cameras.length > 0 || scene.trajectory !== null;
  if (!scene.splat) {
    document.body.dataset.status = "no-model";
    if (!otherLayers) {
      // Nothing to draw, so nothing to steer either.
      // (style, not the hidden attribute: the panel's labels are display: block)
      document.getElementById("mode").closest("label").style.display = "none";
      report("no-model", scene.error);
      return;
    }
  }

  const view = document.getElementById("view");
  const renderer = new THREE.WebGLRenderer({ antialias: false });
  renderer.setPixelRatio(window.devicePixelRatio);
  view.appendChild(renderer.domElement);
  const world = new THREE.Scene();
  world.background = new THREE.Color(0, 0, 0);
  world.add(new SparkRenderer({ renderer }));
  const root = new THREE.Group();
  root.quaternion.copy(rootRotation(scene.up));
  world.add(root);

  const { center, radius } = scene.bounds;
  const camera = new THREE.PerspectiveCamera(60, 1, radius * 1e-3, radius * 100);
  const toWorld = (p) => new THREE.Vector3(...p).applyQuaternion(root.quaternion);
  const target = toWorld(center);
  const first = scene.cameras[0];
  if (first) {
    // Start where the first camera stood, looking where it looked.
    camera.position.copy(toWorld(first.position));
    camera.quaternion
      .copy(root.quaternion)
      .multiply(new THREE.Quaternion(...first.rotation_xyzw))
      .multiply(OPENCV_TO_GL);
    camera.fov = THREE.MathUtils.radToDeg(2 * Math.atan(first.height / (2 * first.fy)));
    const forward = new THREE.Vector3(0, 0, -1).applyQuaternion(camera.quaternion);
    const along = Math.max(target.clone().sub(camera.position).dot(forward), 0.1 * radius);
    target.copy(camera.position).addScaledVector(forward, along);
  } else {
    // A splat alone: an OpenCV camera looking along +z at its centre.
    camera.position.copy(toWorld([center[0], center[1], center[2] - 2 * radius]));
    camera.lookAt(target);
  }
  camera.updateProjectionMatrix();

  const orbit = new OrbitControls(camera, renderer.domElement);
  orbit.target.copy(target);
  orbit.update();
  const fly = new SparkControls({ canvas: renderer.domElement });
  fly.fpsMovement.moveSpeed = Math.max(radius * 0.25, 0.1);
  const setFly = (on) => {
    orbit.enabled = !on;
    fly.fpsMovement.enable = on;
    fly.pointerControls.enable = on;
    if (!on) {
      const forward = new THREE.Vector3(0, 0, -1).applyQuaternion(camera.quaternion);
      orbit.target.copy(camera.position).addScaledVector(forward, radius);
      orbit.update();
    }
  };
  setFly(false);

  const panel = document.getElementById("layers");
  const splat = scene.splat ? new SplatMesh({ url: scene.splat.url }) : null;
  if (splat) {
    root.add(splat);
    toggle(panel, `trained splat (${scene.splat.count} Gaussians)`, true, (on) => {
      splat.visible = on;
    });
  }
  for (const cloud of scene.init_clouds) {
    let points = null;
    toggle(panel, `init cloud ${cloud.label} (${cloud.count} points)`, false, async (on) => {
      if (on && !points) {
        setStatus(`loading init cloud ${cloud.label}…`);
        points = await initPoints(cloud.url).catch((e) => {
          fail(`init cloud ${cloud.url}: ${e}`);
          return null;
        });
        if (points) root.add(points);
        setStatus("");
      }
      if (points) points.visible = on;
    });
  }
  if (scene.cameras.length > 0) {
    const frusta = frustaLines(scene.cameras, scene.frustum_depth);
    root.add(frusta);
    toggle(panel, `camera frusta (${scene.cameras.length})`, true, (on) => {
      frusta.visible = on;
    });
  }
  if (scene.trajectory) {
    const line = polyline(scene.trajectory.points, 0x40ff80);
    root.add(line);
    toggle(panel, `${scene.trajectory.label} (${scene.trajectory.points.length} poses)`, true, (on) => {
      line.visible = on;
    });
  }
  const modes = document.getElementById("mode");
  modes.addEventListener("change", () => setFly(modes.value === "fly"));

  // Checked before every frame, not on a resize event: a resize (headless
  // Chromium resizes the viewport for --screenshot) must not clear the
  // canvas after the frame was drawn at the old size.
  const resize = () => {
    const w = Math.max(view.clientWidth, 1);
    const h = Math.max(view.clientHeight, 1);
    const size = renderer.getSize(new THREE.Vector2());
    if (size.x === w && size.y === h) return;
    renderer.setSize(w, h, false);
    camera.aspect = w / h;
    camera.updateProjectionMatrix();
  };
  resize();

  let loadedAt = null;
  if (splat) {
    setStatus(`loading ${scene.splat.url}…`);
    splat.initialized.then(
      () => {
        loadedAt = performance.now();
        setStatus("");
        report("loaded", `${splat.numSplats} Gaussians`);
      },
      (e) => fail(`the splat ${scene.splat.url} could not be loaded as a 3DGS PLY: ${e}`),
    );
  } else {
    // No model to wait for: the other layers are drawn from the start.
    loadedAt = performance.now();
  }

  // The first frame counts once the splat has been drawn for a few frames
  // and a moment (Spark sorts in a worker; the first draws may precede
  // the first sort).
  let framesSinceLoad = 0;
  let firstFrame = false;
  renderer.setAnimationLoop(() => {
    resize();
    if (orbit.enabled) orbit.update();
    else fly.update(camera);
    renderer.render(world, camera);
    if (loadedAt === null || firstFrame) return;
    framesSinceLoad += 1;
    if (framesSinceLoad >= 10 && performance.now() - loadedAt > 300) {
      firstFrame = true;
      if (!failed && splat) document.body.dataset.status = "rendered";
      report("first-frame", `${renderer.domElement.width}x${renderer.domElement.height}`);
    }
  });
}

main().catch((e) => fail(`viewer: ${e}`));
