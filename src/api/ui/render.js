// The service's renderer in JavaScript, pixel for pixel the GGX / Cook-Torrance model of
// models/mattransfer/bundle/render.py (which the bundle's render_* graphs are exported from): a
// plane of `size` world units at z = 0 under a point light at `position` (kind "point",
// inverse-square falloff) or a directional light from direction `position` (kind "dir"), seen from
// `camera`; sRGB albedo with gamma 2.2, Schlick-Gaussian Fresnel, Smith-Schlick geometry. It runs
// on the CPU into a 2D canvas, so it needs no WebGL and gives the same numbers in every browser.
"use strict";

(function (global) {
  const EPS = 1e-6;

  // Decoded 8-bit maps as the service writes them (albedo sRGB, normal (n + 1) / 2 with +Y up
  // unless `directx`, roughness grey, specular RGB) -> planes of the renderer's inputs.
  function prepareMaps(maps, width, height, directx) {
    const n = width * height;
    const out = {
      width, height,
      albedo: new Float32Array(3 * n), normal: new Float32Array(3 * n),
      rough: new Float32Array(n), f0: new Float32Array(3 * n),
    };
    const sy = directx ? -1 : 1;
    for (let i = 0; i < n; i++) {
      const q = 4 * i;
      for (let c = 0; c < 3; c++) {
        out.albedo[3 * i + c] = maps.albedo[q + c] / 255;
        out.f0[3 * i + c] = maps.specular[q + c] / 255;
      }
      const nx = 2 * maps.normal[q] / 255 - 1;
      const ny = sy * (2 * maps.normal[q + 1] / 255 - 1);
      // As split_maps: z from x and y, then normalised.
      const nz = Math.sqrt(Math.max(1 - nx * nx - ny * ny, EPS));
      const len = Math.sqrt(nx * nx + ny * ny + nz * nz);
      out.normal[3 * i] = nx / len;
      out.normal[3 * i + 1] = ny / len;
      out.normal[3 * i + 2] = nz / len;
      out.rough[i] = maps.roughness[q] / 255;
    }
    return out;
  }

  function normalize(v) {
    const s = Math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2] + EPS);
    return [v[0] / s, v[1] / s, v[2] / s];
  }

  // Render prepared maps under `light` ({kind, position, camera, power, size}) into RGBA bytes
  // (`out`, width * height * 4, alpha set to 255).
  function render(m, light, out) {
    const { width: w, height: h } = m;
    const dir = light.kind === "dir";
    const [lx, ly, lz] = light.position;
    const [cx, cy, cz] = light.camera;
    const size = light.size;
    for (let y = 0; y < h; y++) {
      // plane_positions: pixel centres at (x, -y, 0) * size, the map's centre at the origin.
      const py = -((y + 0.5) / h - 0.5) * size;
      for (let x = 0; x < w; x++) {
        const px = ((x + 0.5) / w - 0.5) * size;
        const i = y * w + x;
        let toL, dist2;
        if (dir) {
          toL = [lx, ly, lz];
          dist2 = 1;
        } else {
          toL = [lx - px, ly - py, lz];
          dist2 = toL[0] * toL[0] + toL[1] * toL[1] + toL[2] * toL[2];
        }
        const l = normalize(toL);
        const v = normalize([cx - px, cy - py, cz]);
        const hv = normalize([l[0] + v[0], l[1] + v[1], l[2] + v[2]]);
        const n0 = m.normal[3 * i], n1 = m.normal[3 * i + 1], n2 = m.normal[3 * i + 2];
        const nl = Math.max(n0 * l[0] + n1 * l[1] + n2 * l[2], EPS);
        const nv = Math.max(n0 * v[0] + n1 * v[1] + n2 * v[2], EPS);
        const nh = Math.max(n0 * hv[0] + n1 * hv[1] + n2 * hv[2], EPS);
        const vh = Math.max(v[0] * hv[0] + v[1] * hv[1] + v[2] * hv[2], EPS);
        const alpha = m.rough[i] * m.rough[i];
        const a2 = alpha * alpha;
        const den = nh * nh * (a2 - 1) + 1;
        const d = a2 / (Math.PI * den * den);
        const k = alpha * 0.5;
        const g = (nl / (nl * (1 - k) + k)) * (nv / (nv * (1 - k) + k));
        const fw = Math.pow(2, (-5.55473 * vh - 6.98316) * vh);
        for (let c = 0; c < 3; c++) {
          const f0 = m.f0[3 * i + c];
          const fresnel = f0 + (1 - f0) * fw;
          const spec = d * fresnel * g / (4 * nl * nv);
          const diffuse = Math.pow(Math.max(m.albedo[3 * i + c], EPS), 2.2) / Math.PI * (1 - f0);
          const radiance = (diffuse + spec) * nl / dist2 * light.power[c];
          const srgb = Math.pow(Math.min(Math.max(radiance, EPS), 1), 1 / 2.2);
          out[4 * i + c] = Math.round(srgb * 255);
        }
        out[4 * i + 3] = 255;
      }
    }
    return out;
  }

  global.MTRender = { prepareMaps, render };
})(typeof window !== "undefined" ? window : globalThis);
