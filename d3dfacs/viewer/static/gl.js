// A small WebGL mesh view: per-vertex colours or a UV texture, a head light,
// mouse rotate and zoom.
"use strict";

const VERTEX_SHADER = `
attribute vec3 position; attribute vec3 normal; attribute vec3 colour; attribute vec2 uv;
uniform mat4 model; uniform mat4 projection;
varying vec3 vColour; varying vec3 vNormal; varying vec2 vUV;
void main() {
  vec4 p = model * vec4(position, 1.0);
  vNormal = mat3(model) * normal; vColour = colour; vUV = uv;
  gl_Position = projection * p;
}`;
const FRAGMENT_SHADER = `
precision mediump float;
varying vec3 vColour; varying vec3 vNormal; varying vec2 vUV;
uniform bool textured; uniform sampler2D image;
void main() {
  float light = abs(dot(normalize(vNormal), vec3(0.0, 0.0, 1.0)));
  vec3 albedo = textured ? texture2D(image, vUV).rgb : vColour;
  gl_FragColor = vec4(albedo * (0.35 + 0.65 * light), 1.0);
}`;

function compile(gl, kind, source) {
  const shader = gl.createShader(kind);
  gl.shaderSource(shader, source);
  gl.compileShader(shader);
  if (!gl.getShaderParameter(shader, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(shader));
  return shader;
}

function multiply(a, b) {  // 4x4 column-major
  const out = new Float32Array(16);
  for (let c = 0; c < 4; c++) for (let r = 0; r < 4; r++) {
    let s = 0;
    for (let k = 0; k < 4; k++) s += a[k * 4 + r] * b[c * 4 + k];
    out[c * 4 + r] = s;
  }
  return out;
}

class MeshView {
  constructor(canvas) {
    this.canvas = canvas;
    const gl = canvas.getContext("webgl", {preserveDrawingBuffer: true, antialias: true});
    if (!gl) throw new Error("WebGL is not available");
    this.gl = gl;
    this.uint = gl.getExtension("OES_element_index_uint");
    const program = gl.createProgram();
    gl.attachShader(program, compile(gl, gl.VERTEX_SHADER, VERTEX_SHADER));
    gl.attachShader(program, compile(gl, gl.FRAGMENT_SHADER, FRAGMENT_SHADER));
    gl.linkProgram(program);
    this.program = program;
    this.buffers = {position: gl.createBuffer(), normal: gl.createBuffer(),
                    colour: gl.createBuffer(), uv: gl.createBuffer(), index: gl.createBuffer()};
    this.texture = null;
    this.yaw = 0; this.pitch = 0; this.distance = 3.4; this.count = 0;
    this._mouse(canvas);
  }
  _mouse(canvas) {
    let last = null;
    canvas.addEventListener("mousedown", e => { last = [e.clientX, e.clientY]; });
    window.addEventListener("mouseup", () => { last = null; });
    window.addEventListener("mousemove", e => {
      if (!last) return;
      this.yaw += (e.clientX - last[0]) * 0.01;
      this.pitch = Math.max(-1.5, Math.min(1.5, this.pitch + (e.clientY - last[1]) * 0.01));
      last = [e.clientX, e.clientY];
      this.draw();
    });
    canvas.addEventListener("wheel", e => {
      e.preventDefault();
      this.distance = Math.max(1.2, Math.min(8, this.distance * Math.exp(e.deltaY * 0.001)));
      this.draw();
    }, {passive: false});
  }
  setMesh(vertices, faces, colours) {
    const gl = this.gl;
    this.faces = faces.length > 65535 * 3 || vertices.length / 3 > 65535
      ? new Uint32Array(faces) : new Uint16Array(faces);
    gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, this.buffers.index);
    gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, this.faces, gl.STATIC_DRAW);
    this.count = faces.length;
    this.setColours(colours, vertices.length / 3);
    this.setVertices(vertices, true);
  }
  // A UV image (ImageData, OBJ convention: its first row at t = 1) and each
  // vertex's (s, t), flattened; null for none (per-vertex colours).
  setTexture(image, uv) {
    const gl = this.gl;
    if (!image) { this.texture = null; return; }
    this.texture = this.texture || gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, this.texture);
    gl.pixelStorei(gl.UNPACK_FLIP_Y_WEBGL, true);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGB, gl.RGB, gl.UNSIGNED_BYTE, image);
    gl.pixelStorei(gl.UNPACK_FLIP_Y_WEBGL, false);
    // Any size (WebGL 1 has no mipmaps or repeat off powers of two).
    for (const [key, value] of [[gl.TEXTURE_MIN_FILTER, gl.LINEAR], [gl.TEXTURE_MAG_FILTER, gl.LINEAR],
                                [gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE], [gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE]]) {
      gl.texParameteri(gl.TEXTURE_2D, key, value);
    }
    gl.bindBuffer(gl.ARRAY_BUFFER, this.buffers.uv);
    gl.bufferData(gl.ARRAY_BUFFER, new Float32Array(uv), gl.STATIC_DRAW);
  }
  setColours(colours, n) {
    const rgb = new Float32Array(n * 3);
    for (let i = 0; i < n * 3; i++) rgb[i] = colours ? colours[i] / 255 : 0.8;
    const gl = this.gl;
    gl.bindBuffer(gl.ARRAY_BUFFER, this.buffers.colour);
    gl.bufferData(gl.ARRAY_BUFFER, rgb, gl.STATIC_DRAW);
  }
  setVertices(vertices, refit) {
    const v = new Float32Array(vertices), n = v.length / 3;
    if (refit || !this.centre) {
      const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
      for (let i = 0; i < n; i++) for (let k = 0; k < 3; k++) {
        lo[k] = Math.min(lo[k], v[3 * i + k]); hi[k] = Math.max(hi[k], v[3 * i + k]);
      }
      this.centre = lo.map((l, k) => (l + hi[k]) / 2);
      this.radius = Math.max(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) / 2 || 1;
    }
    const normals = new Float32Array(v.length), f = this.faces;
    for (let t = 0; t < f.length; t += 3) {
      const a = 3 * f[t], b = 3 * f[t + 1], c = 3 * f[t + 2];
      const u = [v[b] - v[a], v[b + 1] - v[a + 1], v[b + 2] - v[a + 2]];
      const w = [v[c] - v[a], v[c + 1] - v[a + 1], v[c + 2] - v[a + 2]];
      const nx = u[1] * w[2] - u[2] * w[1], ny = u[2] * w[0] - u[0] * w[2], nz = u[0] * w[1] - u[1] * w[0];
      for (const i of [a, b, c]) { normals[i] += nx; normals[i + 1] += ny; normals[i + 2] += nz; }
    }
    const gl = this.gl;
    gl.bindBuffer(gl.ARRAY_BUFFER, this.buffers.position);
    gl.bufferData(gl.ARRAY_BUFFER, v, gl.DYNAMIC_DRAW);
    gl.bindBuffer(gl.ARRAY_BUFFER, this.buffers.normal);
    gl.bufferData(gl.ARRAY_BUFFER, normals, gl.DYNAMIC_DRAW);
    this.draw();
  }
  draw() {
    const gl = this.gl, p = this.program;
    gl.viewport(0, 0, this.canvas.width, this.canvas.height);
    gl.clearColor(0.106, 0.114, 0.133, 1);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    if (!this.count) return;
    gl.enable(gl.DEPTH_TEST);
    gl.useProgram(p);
    for (const name of ["position", "normal", "colour"]) {
      const at = gl.getAttribLocation(p, name);
      gl.bindBuffer(gl.ARRAY_BUFFER, this.buffers[name]);
      gl.enableVertexAttribArray(at);
      gl.vertexAttribPointer(at, 3, gl.FLOAT, false, 0, 0);
    }
    const uvAt = gl.getAttribLocation(p, "uv");
    if (this.texture) {
      gl.bindBuffer(gl.ARRAY_BUFFER, this.buffers.uv);
      gl.enableVertexAttribArray(uvAt);
      gl.vertexAttribPointer(uvAt, 2, gl.FLOAT, false, 0, 0);
      gl.activeTexture(gl.TEXTURE0);
      gl.bindTexture(gl.TEXTURE_2D, this.texture);
    } else {
      gl.disableVertexAttribArray(uvAt);
      gl.vertexAttrib2f(uvAt, 0, 0);
    }
    gl.uniform1i(gl.getUniformLocation(p, "textured"), this.texture ? 1 : 0);
    gl.uniform1i(gl.getUniformLocation(p, "image"), 0);
    const s = 1 / this.radius, c = this.centre;
    const cy = Math.cos(this.yaw), sy = Math.sin(this.yaw), cp = Math.cos(this.pitch), sp = Math.sin(this.pitch);
    const scale = new Float32Array([s, 0, 0, 0, 0, s, 0, 0, 0, 0, s, 0, -c[0] * s, -c[1] * s, -c[2] * s, 1]);
    const rotY = new Float32Array([cy, 0, -sy, 0, 0, 1, 0, 0, sy, 0, cy, 0, 0, 0, 0, 1]);
    const rotX = new Float32Array([1, 0, 0, 0, 0, cp, sp, 0, 0, -sp, cp, 0, 0, 0, 0, 1]);
    const move = new Float32Array([1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, -this.distance, 1]);
    const model = multiply(move, multiply(rotX, multiply(rotY, scale)));
    const near = 0.1, far = 20, fov = 1 / Math.tan(0.35), aspect = this.canvas.width / this.canvas.height;
    const projection = new Float32Array([fov / aspect, 0, 0, 0, 0, fov, 0, 0, 0, 0,
      (far + near) / (near - far), -1, 0, 0, 2 * far * near / (near - far), 0]);
    gl.uniformMatrix4fv(gl.getUniformLocation(p, "model"), false, model);
    gl.uniformMatrix4fv(gl.getUniformLocation(p, "projection"), false, projection);
    gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, this.buffers.index);
    gl.drawElements(gl.TRIANGLES, this.count,
      this.faces instanceof Uint32Array ? gl.UNSIGNED_INT : gl.UNSIGNED_SHORT, 0);
    this.canvas.dataset.drawn = String(Number(this.canvas.dataset.drawn || 0) + 1);
  }
}
window.MeshView = MeshView;
