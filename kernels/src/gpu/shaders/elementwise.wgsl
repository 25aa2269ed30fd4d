// kernels / GPU backend: per-element and per-voxel ops of the U-Net on
// [C, X, Y, Z] tensors (Z fastest): ELU, per-channel affine (folded batch
// norm), copy at an offset (channel concat), softmax over channels.
// Every entry point walks its range with a grid-stride loop, so the host may
// cap the workgroup count.

struct Params {
    // Elements to write (or voxels, for softmax).
    n: u32,
    // Voxels per channel.
    plane: u32,
    // Channels (softmax) or destination offset (copy_at).
    c: u32,
    alpha: f32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;
// Per-channel parameters: scale[c] then shift[c] (affine).
@group(0) @binding(3) var<storage, read> a: array<f32>;
@group(0) @binding(4) var<storage, read> unused: array<u32>;

const WG: u32 = 256u;

@compute @workgroup_size(WG)
fn elu(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    for (var i = gid.x; i < P.n; i += nwg.x * WG) {
        let v = x[i];
        y[i] = select(P.alpha * (exp(v) - 1.0), v, v > 0.0);
    }
}

@compute @workgroup_size(WG)
fn affine(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let channels = P.n / P.plane;
    for (var i = gid.x; i < P.n; i += nwg.x * WG) {
        let c = i / P.plane;
        y[i] = fma(x[i], a[c], a[channels + c]);
    }
}

@compute @workgroup_size(WG)
fn copy_at(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    for (var i = gid.x; i < P.n; i += nwg.x * WG) {
        y[P.c + i] = x[i];
    }
}

@compute @workgroup_size(WG)
fn softmax(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    for (var p = gid.x; p < P.n; p += nwg.x * WG) {
        var m = x[p];
        for (var k = 1u; k < P.c; k++) {
            m = max(m, x[k * P.plane + p]);
        }
        var s = 0.0;
        for (var k = 0u; k < P.c; k++) {
            let e = exp(x[k * P.plane + p] - m);
            y[k * P.plane + p] = e;
            s += e;
        }
        let inv = 1.0 / s;
        for (var k = 0u; k < P.c; k++) {
            y[k * P.plane + p] *= inv;
        }
    }
}
