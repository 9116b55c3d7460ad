// Entry of the vendored three.js bundle (three-bundle.min.js): the parts of three.js the
// report's 3D viewer (viewer.js) uses, plus OrbitControls, exposed as the global ECSV_THREE.
// Rebuild: see README.md in this folder.
export {
  AmbientLight, BufferAttribute, BufferGeometry, DirectionalLight, DoubleSide, Float32BufferAttribute,
  Group, Line, LineBasicMaterial, LineSegments, Mesh, MeshLambertMaterial, PerspectiveCamera, Points,
  PointsMaterial, REVISION, Scene, WebGLRenderer,
} from 'three';
export { OrbitControls } from 'three/examples/jsm/controls/OrbitControls.js';
