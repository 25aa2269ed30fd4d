// kernels / GPU backend: resolution changes on [C, X, Y, Z] tensors: plain
// max-pool 2 (U-Net), trilinear x2 upsampling with align_corners = false
// (U-Net), and the equivariant max-pool 2 of the E3CNN (0e copies by value;
// every other irrep copy taken whole from the first window voxel of largest
// squared norm).

struct Params {
    // Output work items (elements; copies x voxels for e3pool).
    n: u32,
    // Input dims.
    dx: u32,
    dy: u32,
    dz: u32,
    // Irrep copies (e3pool).
    copies: u32,
    _p0: u32,
    _p1: u32,
    _p2: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;
@group(0) @binding(3) var<storage, read> unused: array<f32>;
// e3pool: per copy (first channel, components, is 0e).
@group(0) @binding(4) var<storage, read> copies: array<vec4<u32>>;

const WG: u32 = 256u;

@compute @workgroup_size(WG)
fn maxpool2(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let ox = P.dx / 2u;
    let oy = P.dy / 2u;
    let oz = P.dz / 2u;
    let on = ox * oy * oz;
    let n_in = P.dx * P.dy * P.dz;
    for (var i = gid.x; i < P.n; i += nwg.x * WG) {
        let c = i / on;
        let q = i % on;
        let qz = q % oz;
        let qy = (q / oz) % oy;
        let qx = q / (oz * oy);
        var m = -3.4028235e38;
        for (var d = 0u; d < 8u; d++) {
            let px = 2u * qx + (d >> 2u);
            let py = 2u * qy + ((d >> 1u) & 1u);
            let pz = 2u * qz + (d & 1u);
            m = max(m, x[c * n_in + (px * P.dy + py) * P.dz + pz]);
        }
        y[i] = m;
    }
}

// The taps of one output coordinate `t` along an axis of input length `len`.
struct Taps {
    i0: u32,
    i1: u32,
    l: f32,
}

fn taps(t: u32, len: u32) -> Taps {
    let s = max((f32(t) + 0.5) / 2.0 - 0.5, 0.0);
    let i0 = min(u32(floor(s)), len - 1u);
    let i1 = min(i0 + 1u, len - 1u);
    return Taps(i0, i1, s - f32(i0));
}

@compute @workgroup_size(WG)
fn upsample2(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let ox = 2u * P.dx;
    let oy = 2u * P.dy;
    let oz = 2u * P.dz;
    let on = ox * oy * oz;
    let n_in = P.dx * P.dy * P.dz;
    for (var i = gid.x; i < P.n; i += nwg.x * WG) {
        let c = i / on;
        let q = i % on;
        let tz = taps(q % oz, P.dz);
        let ty = taps((q / oz) % oy, P.dy);
        let tx = taps(q / (oz * oy), P.dx);
        let base = c * n_in;
        let r00 = base + (tx.i0 * P.dy + ty.i0) * P.dz;
        let r01 = base + (tx.i0 * P.dy + ty.i1) * P.dz;
        let r10 = base + (tx.i1 * P.dy + ty.i0) * P.dz;
        let r11 = base + (tx.i1 * P.dy + ty.i1) * P.dz;
        let w00 = (1.0 - tx.l) * (1.0 - ty.l);
        let w01 = (1.0 - tx.l) * ty.l;
        let w10 = tx.l * (1.0 - ty.l);
        let w11 = tx.l * ty.l;
        let a = w00 * x[r00 + tz.i0] + w01 * x[r01 + tz.i0] + w10 * x[r10 + tz.i0] + w11 * x[r11 + tz.i0];
        let b = w00 * x[r00 + tz.i1] + w01 * x[r01 + tz.i1] + w10 * x[r10 + tz.i1] + w11 * x[r11 + tz.i1];
        y[i] = (1.0 - tz.l) * a + tz.l * b;
    }
}

@compute @workgroup_size(WG)
fn e3pool(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let ox = P.dx / 2u;
    let oy = P.dy / 2u;
    let oz = P.dz / 2u;
    let on = ox * oy * oz;
    let n_in = P.dx * P.dy * P.dz;
    for (var i = gid.x; i < P.n; i += nwg.x * WG) {
        let u = i / on;
        let q = i % on;
        let qz = q % oz;
        let qy = (q / oz) % oy;
        let qx = q / (oz * oy);
        let cp = copies[u];
        let off = cp.x;
        let dim = cp.y;
        if cp.z != 0u {
            var m = -3.4028235e38;
            for (var d = 0u; d < 8u; d++) {
                let p = ((2u * qx + (d >> 2u)) * P.dy + 2u * qy + ((d >> 1u) & 1u)) * P.dz + 2u * qz + (d & 1u);
                m = max(m, x[off * n_in + p]);
            }
            y[off * on + q] = m;
        } else {
            var best = 0u;
            var best_n = -3.4028235e38;
            for (var d = 0u; d < 8u; d++) {
                let p = ((2u * qx + (d >> 2u)) * P.dy + 2u * qy + ((d >> 1u) & 1u)) * P.dz + 2u * qz + (d & 1u);
                var s = 0.0;
                for (var m = 0u; m < dim; m++) {
                    let v = x[(off + m) * n_in + p];
                    s += v * v;
                }
                if s > best_n {
                    best_n = s;
                    best = p;
                }
            }
            for (var m = 0u; m < dim; m++) {
                y[(off + m) * on + q] = x[(off + m) * n_in + best];
            }
        }
    }
}
