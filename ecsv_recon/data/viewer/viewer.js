// The ecsv-recon report's 3D viewer (part of ecsv-recon, GPL-3.0-or-later). It draws the
// scene packed by ecsv_recon/export/viewer.py:scene_payload with three.js (MIT, vendored in
// three-bundle.min.js as the global ECSV_THREE): the decimated mesh, the consistent cloud
// and the camera path with small frusta; orbit / zoom / pan with OrbitControls.
// The container gets data-state="ready" once the first frame is drawn, "error" otherwise.
function ecsvViewer(root, scene) {
  "use strict";
  function fail(text) {
    root.dataset.state = "error";
    root.querySelector(".ecsv-viewer-msg").textContent = text;
    console.error("ecsv-recon viewer: " + text);
  }
  try {
    ecsvViewerBuild(root, scene, fail);
  } catch (e) {
    fail("could not draw the scene (" + e + ")");
  }
}

function ecsvViewerBuild(root, scene, fail) {
  "use strict";
  const msg = root.querySelector(".ecsv-viewer-msg");
  const canvas = root.querySelector("canvas");
  const T = window.ECSV_THREE;
  if (!T) return fail("three.js did not load");
  let renderer;
  try {
    renderer = new T.WebGLRenderer({ canvas: canvas, antialias: true, preserveDrawingBuffer: true });
  } catch (e) {
    return fail("WebGL is not available in this browser (" + e.message + ")");
  }
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  renderer.setClearColor(0x1d2024, 1);

  const lo = scene.lo, ext = [0, 1, 2].map(function (k) { return Math.max(scene.hi[k] - lo[k], 1e-6); });
  const mid = [0, 1, 2].map(function (k) { return lo[k] + ext[k] / 2; });
  // geometry is drawn relative to the box centre (float32 precision), the group moves it back
  function bytes(b64) {
    const s = atob(b64), a = new Uint8Array(s.length);
    for (let i = 0; i < s.length; i++) a[i] = s.charCodeAt(i);
    return a;
  }
  function positions(b64) {
    const u = new Uint16Array(bytes(b64).buffer), out = new Float32Array(u.length);
    for (let i = 0; i < u.length; i++) { const k = i % 3; out[i] = lo[k] + (u[i] / 65535) * ext[k] - mid[k]; }
    return out;
  }
  const lut = new Float32Array(256); // sRGB byte -> linear (three.js works in linear light)
  for (let i = 0; i < 256; i++) { const c = i / 255; lut[i] = c <= 0.04045 ? c / 12.92 : Math.pow((c + 0.055) / 1.055, 2.4); }
  function colours(b64) {
    const b = bytes(b64), out = new Float32Array(b.length);
    for (let i = 0; i < b.length; i++) out[i] = lut[b[i]];
    return out;
  }

  const world = new T.Scene();
  const group = new T.Group();
  group.position.set(mid[0], mid[1], mid[2]);
  world.add(group);
  const layers = {};

  if (scene.mesh.triangles > 0) {
    const g = new T.BufferGeometry();
    g.setAttribute("position", new T.BufferAttribute(positions(scene.mesh.positions), 3));
    g.setAttribute("color", new T.BufferAttribute(colours(scene.mesh.colors), 3));
    g.setIndex(new T.BufferAttribute(new Uint32Array(bytes(scene.mesh.indices).buffer), 1));
    g.computeVertexNormals();
    layers.mesh = new T.Mesh(g, new T.MeshLambertMaterial({ vertexColors: true, side: T.DoubleSide }));
    group.add(layers.mesh);
  }
  if (scene.cloud.points > 0) {
    const g = new T.BufferGeometry();
    g.setAttribute("position", new T.BufferAttribute(positions(scene.cloud.positions), 3));
    g.setAttribute("color", new T.BufferAttribute(colours(scene.cloud.colors), 3));
    layers.cloud = new T.Points(g, new T.PointsMaterial({ size: 2, sizeAttenuation: false, vertexColors: true }));
    layers.cloud.visible = false;
    group.add(layers.cloud);
  }
  if (scene.cameras.length > 0) {
    const cams = new T.Group(), s = scene.camera_size, path = [], seg = [];
    const every = Math.max(1, Math.ceil(scene.cameras.length / 60));
    scene.cameras.forEach(function (m, i) {
      // m: rows 0-2 of T_wc; columns are the camera axes x (right), y (down), z (forward)
      const c = [m[3] - mid[0], m[7] - mid[1], m[11] - mid[2]];
      path.push(c[0], c[1], c[2]);
      if (i % every && i !== scene.cameras.length - 1) return;
      const corner = function (x, y) {
        return [0, 1, 2].map(function (r) { return c[r] + s * (x * m[4 * r] + y * m[4 * r + 1] + m[4 * r + 2]); });
      };
      const q = [corner(-0.6, -0.4), corner(0.6, -0.4), corner(0.6, 0.4), corner(-0.6, 0.4)];
      for (let k = 0; k < 4; k++) {
        seg.push.apply(seg, c.concat(q[k]));
        seg.push.apply(seg, q[k].concat(q[(k + 1) % 4]));
      }
    });
    const pg = new T.BufferGeometry();
    pg.setAttribute("position", new T.Float32BufferAttribute(path, 3));
    cams.add(new T.Line(pg, new T.LineBasicMaterial({ color: 0xff6a00 })));
    const fg = new T.BufferGeometry();
    fg.setAttribute("position", new T.Float32BufferAttribute(seg, 3));
    cams.add(new T.LineSegments(fg, new T.LineBasicMaterial({ color: 0xffc400 })));
    const start = new T.BufferGeometry();
    start.setAttribute("position", new T.Float32BufferAttribute(path.slice(0, 3), 3));
    cams.add(new T.Points(start, new T.PointsMaterial({ size: 9, sizeAttenuation: false, color: 0x30d050 })));
    layers.cameras = cams;
    group.add(cams);
  }

  const diag = Math.hypot(ext[0], ext[1], ext[2]);
  const v = scene.view;
  const camera = new T.PerspectiveCamera(v.fov_y_deg, 1, diag * 1e-4, diag * 20);
  camera.up.set(v.up[0], v.up[1], v.up[2]);
  world.add(camera);
  world.add(new T.AmbientLight(0xffffff, 1.6));
  const head = new T.DirectionalLight(0xffffff, 1.6); // a head light: follows the camera
  head.position.set(0.3, 1, 0.5);
  camera.add(head);
  camera.add(head.target);
  const controls = new T.OrbitControls(camera, canvas);
  function reset() {
    camera.position.set(v.eye[0], v.eye[1], v.eye[2]);
    controls.target.set(v.target[0], v.target[1], v.target[2]);
    controls.update();
  }
  function render() { renderer.render(world, camera); }
  function resize() {
    const w = Math.max(1, canvas.clientWidth), h = Math.max(1, canvas.clientHeight);
    renderer.setSize(w, h, false);
    camera.aspect = w / h;
    camera.updateProjectionMatrix();
    render();
  }
  controls.addEventListener("change", render);
  root.querySelectorAll("input[data-layer]").forEach(function (box) {
    const obj = layers[box.dataset.layer];
    if (!obj) { box.disabled = true; box.checked = false; return; }
    box.checked = obj.visible;
    box.addEventListener("change", function () { obj.visible = box.checked; render(); });
  });
  root.querySelector("button[data-action=reset]").addEventListener("click", function () { reset(); render(); });
  msg.textContent = "mesh: " + scene.mesh.triangles.toLocaleString("en") + " of " +
    scene.mesh.triangles_full.toLocaleString("en") + " triangles \u00b7 cloud: " +
    scene.cloud.points.toLocaleString("en") + " of " + scene.cloud.points_full.toLocaleString("en") +
    " points \u00b7 " + scene.cameras.length + " cameras (green: first)";
  reset();
  if (window.ResizeObserver) new ResizeObserver(resize).observe(canvas);
  resize();
  requestAnimationFrame(function () { root.dataset.state = "ready"; });
}
