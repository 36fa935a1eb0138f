// WebGL2 renderer: particles as sphere impostors coloured by object id, colliders (capsule, box,
// sphere) as shaded meshes, an orbit camera. No dependencies.

const PALETTE = [
  [0.93, 0.72, 0.45], [0.45, 0.70, 0.93], [0.55, 0.85, 0.50],
  [0.90, 0.50, 0.55], [0.75, 0.60, 0.90], [0.95, 0.90, 0.50],
];

const POINT_VS = `#version 300 es
layout(location=0) in vec3 pos;
layout(location=1) in float obj;
uniform mat4 viewProj;
uniform float pointScale;
out vec3 color;
const vec3 palette[6] = vec3[6](${PALETTE.map((c) => `vec3(${c.join(",")})`).join(",")});
void main() {
  vec4 p = viewProj * vec4(pos, 1.0);
  gl_Position = p;
  gl_PointSize = max(1.5, pointScale / p.w);
  color = palette[int(obj) % 6];
}`;
const POINT_FS = `#version 300 es
precision mediump float;
in vec3 color;
out vec4 frag;
void main() {
  vec2 d = gl_PointCoord * 2.0 - 1.0;
  float q = dot(d, d);
  if (q > 1.0) discard;
  vec3 n = vec3(d.x, -d.y, sqrt(1.0 - q));
  float k = 0.35 + 0.65 * max(dot(n, normalize(vec3(-0.3, 0.8, 0.6))), 0.0);
  frag = vec4(color * k, 1.0);
}`;
const MESH_VS = `#version 300 es
layout(location=0) in vec3 pos;
layout(location=1) in vec3 nrm;
uniform mat4 viewProj;
uniform mat4 model;
out vec3 n;
void main() { gl_Position = viewProj * model * vec4(pos, 1.0); n = mat3(model) * nrm; }`;
const MESH_FS = `#version 300 es
precision mediump float;
in vec3 n;
uniform vec3 tint;
out vec4 frag;
void main() {
  float k = 0.35 + 0.65 * max(dot(normalize(n), normalize(vec3(-0.4, 1.0, -0.5))), 0.0);
  frag = vec4(tint * k, 1.0);
}`;

function compile(gl, vs, fs) {
  const prog = gl.createProgram();
  for (const [type, src] of [[gl.VERTEX_SHADER, vs], [gl.FRAGMENT_SHADER, fs]]) {
    const s = gl.createShader(type);
    gl.shaderSource(s, src);
    gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
    gl.attachShader(prog, s);
  }
  gl.linkProgram(prog);
  if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(prog));
  return prog;
}

// Unit meshes: sphere (radius 1), cylinder (radius 1, z in [-1, 1]), cube ([-1, 1]^3).
function sphereMesh(seg = 16) {
  const v = [];
  for (let i = 0; i < seg; i++) for (let j = 0; j < 2 * seg; j++) {
    const quad = [[i, j], [i + 1, j], [i + 1, j + 1], [i, j], [i + 1, j + 1], [i, j + 1]];
    for (const [a, b] of quad) {
      const th = (a / seg) * Math.PI, ph = (b / (2 * seg)) * 2 * Math.PI;
      const p = [Math.sin(th) * Math.cos(ph), Math.sin(th) * Math.sin(ph), Math.cos(th)];
      v.push(...p, ...p);
    }
  }
  return new Float32Array(v);
}
function cylinderMesh(seg = 24) {
  const v = [];
  for (let j = 0; j < seg; j++) {
    const a0 = (j / seg) * 2 * Math.PI, a1 = ((j + 1) / seg) * 2 * Math.PI;
    const c0 = [Math.cos(a0), Math.sin(a0)], c1 = [Math.cos(a1), Math.sin(a1)];
    for (const [c, z] of [[c0, -1], [c1, -1], [c1, 1], [c0, -1], [c1, 1], [c0, 1]]) v.push(c[0], c[1], z, c[0], c[1], 0);
  }
  return new Float32Array(v);
}
function cubeMesh() {
  const v = [];
  for (let axis = 0; axis < 3; axis++) for (const s of [-1, 1]) {
    const n = [0, 0, 0]; n[axis] = s;
    const u = (axis + 1) % 3, w = (axis + 2) % 3;
    for (const [a, b] of [[-1, -1], [1, -1], [1, 1], [-1, -1], [1, 1], [-1, 1]]) {
      const p = [0, 0, 0]; p[axis] = s; p[u] = a; p[w] = b;
      v.push(...p, ...n);
    }
  }
  return new Float32Array(v);
}

// Column-major 4x4 helpers.
function mul(a, b) {
  const o = new Float32Array(16);
  for (let c = 0; c < 4; c++) for (let r = 0; r < 4; r++) {
    let s = 0;
    for (let k = 0; k < 4; k++) s += a[k * 4 + r] * b[c * 4 + k];
    o[c * 4 + r] = s;
  }
  return o;
}
function perspective(fovy, aspect, near, far) {
  const f = 1 / Math.tan(fovy / 2), o = new Float32Array(16);
  o[0] = f / aspect; o[5] = f; o[10] = (far + near) / (near - far); o[11] = -1; o[14] = (2 * far * near) / (near - far);
  return o;
}
function lookAt(eye, target) {
  const f = norm(sub(target, eye)), r = norm(cross(f, [0, 1, 0])), u = cross(r, f);
  return new Float32Array([r[0], u[0], -f[0], 0, r[1], u[1], -f[1], 0, r[2], u[2], -f[2], 0,
    -dot(r, eye), -dot(u, eye), dot(f, eye), 1]);
}
const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const norm = (a) => { const l = Math.hypot(...a) || 1; return [a[0] / l, a[1] / l, a[2] / l]; };

// Model matrix from position, quaternion (x, y, z, w) and per-axis scale.
function trs(p, q, s) {
  const [x, y, z, w] = q;
  const m = [
    1 - 2 * (y * y + z * z), 2 * (x * y + z * w), 2 * (x * z - y * w),
    2 * (x * y - z * w), 1 - 2 * (x * x + z * z), 2 * (y * z + x * w),
    2 * (x * z + y * w), 2 * (y * z - x * w), 1 - 2 * (x * x + y * y),
  ];
  return new Float32Array([m[0] * s[0], m[1] * s[0], m[2] * s[0], 0, m[3] * s[1], m[4] * s[1], m[5] * s[1], 0,
    m[6] * s[2], m[7] * s[2], m[8] * s[2], 0, p[0], p[1], p[2], 1]);
}

export class Renderer {
  constructor(canvas) {
    const gl = canvas.getContext("webgl2", { antialias: true, preserveDrawingBuffer: true });
    if (!gl) throw new Error("WebGL2 is not available in this browser");
    this.gl = gl;
    this.canvas = canvas;
    this.points = compile(gl, POINT_VS, POINT_FS);
    this.mesh = compile(gl, MESH_VS, MESH_FS);
    this.posBuf = gl.createBuffer();
    this.objBuf = gl.createBuffer();
    this.pointVao = gl.createVertexArray();
    gl.bindVertexArray(this.pointVao);
    gl.bindBuffer(gl.ARRAY_BUFFER, this.posBuf);
    gl.enableVertexAttribArray(0);
    gl.vertexAttribPointer(0, 3, gl.FLOAT, false, 0, 0);
    gl.bindBuffer(gl.ARRAY_BUFFER, this.objBuf);
    gl.enableVertexAttribArray(1);
    gl.vertexAttribPointer(1, 1, gl.UNSIGNED_BYTE, false, 0, 0);
    this.meshes = {};
    for (const [name, data] of [["sphere", sphereMesh()], ["cylinder", cylinderMesh()], ["cube", cubeMesh()]]) {
      const vao = gl.createVertexArray(), buf = gl.createBuffer();
      gl.bindVertexArray(vao);
      gl.bindBuffer(gl.ARRAY_BUFFER, buf);
      gl.bufferData(gl.ARRAY_BUFFER, data, gl.STATIC_DRAW);
      gl.enableVertexAttribArray(0);
      gl.vertexAttribPointer(0, 3, gl.FLOAT, false, 24, 0);
      gl.enableVertexAttribArray(1);
      gl.vertexAttribPointer(1, 3, gl.FLOAT, false, 24, 12);
      this.meshes[name] = { vao, count: data.length / 6 };
    }
    gl.bindVertexArray(null);
    // Orbit camera around the dough.
    this.orbit = { yaw: -Math.PI / 2, pitch: 0.75, dist: 1.05, target: [0.5, 0.08, 0.55] };
    this.pointRadius = 0.0045;
  }

  eye() {
    const o = this.orbit;
    return [o.target[0] + o.dist * Math.cos(o.pitch) * Math.cos(o.yaw), o.target[1] + o.dist * Math.sin(o.pitch),
      o.target[2] + o.dist * Math.cos(o.pitch) * Math.sin(o.yaw)];
  }

  attachOrbit(canvas, enabled = () => true) {
    let drag = null;
    canvas.addEventListener("pointerdown", (e) => { if (enabled()) drag = [e.clientX, e.clientY]; });
    window.addEventListener("pointerup", () => { drag = null; });
    window.addEventListener("pointermove", (e) => {
      if (!drag) return;
      this.orbit.yaw += (e.clientX - drag[0]) * 0.01;
      this.orbit.pitch = Math.min(1.5, Math.max(-0.2, this.orbit.pitch + (e.clientY - drag[1]) * 0.01));
      drag = [e.clientX, e.clientY];
    });
    canvas.addEventListener("wheel", (e) => {
      e.preventDefault();
      this.orbit.dist = Math.min(4, Math.max(0.2, this.orbit.dist * Math.exp(e.deltaY * 0.001)));
    }, { passive: false });
  }

  // positions: Float32Array (3 per particle), objects: Uint8Array, colliders: Float32Array with 11
  // numbers per collider: kind (0 sphere, 1 capsule, 2 box), size (3), position (3), quaternion (4).
  draw(positions, objects, colliders) {
    const gl = this.gl, c = this.canvas;
    gl.viewport(0, 0, c.width, c.height);
    gl.clearColor(0.16, 0.18, 0.21, 1);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    gl.enable(gl.DEPTH_TEST);
    const viewProj = mul(perspective(0.7, c.width / c.height, 0.01, 10), lookAt(this.eye(), this.orbit.target));
    const n = positions.length / 3;
    if (n > 0) {
      gl.useProgram(this.points);
      gl.bindVertexArray(this.pointVao);
      gl.bindBuffer(gl.ARRAY_BUFFER, this.posBuf);
      gl.bufferData(gl.ARRAY_BUFFER, positions, gl.DYNAMIC_DRAW);
      gl.bindBuffer(gl.ARRAY_BUFFER, this.objBuf);
      gl.bufferData(gl.ARRAY_BUFFER, objects, gl.DYNAMIC_DRAW);
      gl.uniformMatrix4fv(gl.getUniformLocation(this.points, "viewProj"), false, viewProj);
      const scale = (c.height / (2 * Math.tan(0.35))) * 2 * this.pointRadius;
      gl.uniform1f(gl.getUniformLocation(this.points, "pointScale"), scale);
      gl.drawArrays(gl.POINTS, 0, n);
    }
    if (colliders && colliders.length) {
      gl.useProgram(this.mesh);
      gl.uniformMatrix4fv(gl.getUniformLocation(this.mesh, "viewProj"), false, viewProj);
      gl.uniform3f(gl.getUniformLocation(this.mesh, "tint"), 0.62, 0.64, 0.7);
      const modelLoc = gl.getUniformLocation(this.mesh, "model");
      const drawMesh = (name, m) => {
        gl.uniformMatrix4fv(modelLoc, false, m);
        gl.bindVertexArray(this.meshes[name].vao);
        gl.drawArrays(gl.TRIANGLES, 0, this.meshes[name].count);
      };
      for (let i = 0; i + 11 <= colliders.length; i += 11) {
        const kind = colliders[i], s = [colliders[i + 1], colliders[i + 2], colliders[i + 3]];
        const p = [colliders[i + 4], colliders[i + 5], colliders[i + 6]];
        const q = [colliders[i + 7], colliders[i + 8], colliders[i + 9], colliders[i + 10]];
        if (kind === 0) drawMesh("sphere", trs(p, q, [s[0], s[0], s[0]]));
        else if (kind === 1) {
          const [r, h] = s;
          drawMesh("cylinder", trs(p, q, [r, r, h]));
          for (const sgn of [-1, 1]) {
            const m = trs(p, q, [1, 1, 1]);
            const cpos = [p[0] + m[8] * h * sgn, p[1] + m[9] * h * sgn, p[2] + m[10] * h * sgn];
            drawMesh("sphere", trs(cpos, q, [r, r, r]));
          }
        } else drawMesh("cube", trs(p, q, s));
      }
    }
    gl.bindVertexArray(null);
  }
}
