// kernels / GPU backend: the non-convolution ops of the E3CNN on
// [C, X, Y, Z] tensors: e3nn instance norm (component normalisation, mean
// reduction), the gate (normalised ReLU/tanh on scalars, sigmoid gates on
// the rest) and the output heads (norm-max or mean of unit vectors).
//
// Reductions run in two levels: NCH workgroups per irrep copy (or head)
// write partial results, a small pass combines them. Formulas as the CPU
// reference (`train/BUNDLE.md` §5.2).

struct Params {
    // Voxels per channel.
    n: u32,
    // Partial-result chunks per copy or head.
    nch: u32,
    // Irrep copies (norm), output channels (gate) or head pooling bits (heads).
    count: u32,
    eps: f32,
    // Gate constants (relu, tanh, sigmoid).
    c0: f32,
    c1: f32,
    c2: f32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;
// Partial results of an earlier pass.
@group(0) @binding(3) var<storage, read> partial: array<f32>;
// Norm: two vec4 per copy: (first channel, components, is 0e, -), (weight, bias, -, -) as f32 bits.
// Gate: one vec4 per output channel: (kind 0 relu / 1 tanh / 2 gated, source, gate, -).
@group(0) @binding(4) var<storage, read> table: array<vec4<u32>>;

const WG: u32 = 256u;

var<workgroup> red: array<f32, WG>;
var<workgroup> red_i: array<u32, WG>;
var<workgroup> red3: array<vec3<f32>, WG>;

fn reduce_sum(li: u32, v: f32) -> f32 {
    red[li] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s >>= 1u) {
        if li < s {
            red[li] += red[li + s];
        }
        workgroupBarrier();
    }
    return red[0];
}

// The element range chunk `j` of a copy of `dim` components reduces.
fn chunk_range(j: u32, dim: u32) -> vec2<u32> {
    let total = dim * P.n;
    let per = (total + P.nch - 1u) / P.nch;
    return vec2<u32>(min(j * per, total), min((j + 1u) * per, total));
}

fn copy_mean(u: u32) -> f32 {
    if table[2u * u].z == 0u {
        return 0.0;
    }
    var s = 0.0;
    for (var k = 0u; k < P.nch; k++) {
        s += y[u * P.nch + k];
    }
    return s / f32(P.n);
}

@compute @workgroup_size(WG)
fn norm_sum(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let u = wid.y;
    let cp = table[2u * u];
    var s = 0.0;
    if cp.z != 0u {
        let r = chunk_range(wid.x, cp.y);
        for (var e = r.x + li; e < r.y; e += WG) {
            s += x[cp.x * P.n + e];
        }
    }
    let t = reduce_sum(li, s);
    if li == 0u {
        y[u * P.nch + wid.x] = t;
    }
}

@compute @workgroup_size(WG)
fn norm_sq(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let u = wid.y;
    let cp = table[2u * u];
    let mean = copy_mean(u);
    let r = chunk_range(wid.x, cp.y);
    var s = 0.0;
    for (var e = r.x + li; e < r.y; e += WG) {
        let d = x[cp.x * P.n + e] - mean;
        s = fma(d, d, s);
    }
    let t = reduce_sum(li, s);
    if li == 0u {
        y[(P.count + u) * P.nch + wid.x] = t;
    }
}

@compute @workgroup_size(64)
fn norm_finalize(@builtin(global_invocation_id) gid: vec3<u32>) {
    let u = gid.x;
    if u >= P.count {
        return;
    }
    let cp = table[2u * u];
    let mean = copy_mean(u);
    var sq = 0.0;
    for (var k = 0u; k < P.nch; k++) {
        sq += y[(P.count + u) * P.nch + k];
    }
    let var_ = sq / (f32(P.n) * f32(cp.y));
    let weight = bitcast<f32>(table[2u * u + 1u].x);
    let base = 2u * P.count * P.nch;
    y[base + 2u * u] = mean;
    y[base + 2u * u + 1u] = weight / sqrt(var_ + P.eps);
}

@compute @workgroup_size(WG)
fn norm_apply(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) li: u32, @builtin(num_workgroups) nwg: vec3<u32>) {
    let u = wid.y;
    let cp = table[2u * u];
    let base = 2u * P.count * P.nch;
    let mean = partial[base + 2u * u];
    let scale = partial[base + 2u * u + 1u];
    let bias = bitcast<f32>(table[2u * u + 1u].y);
    let total = cp.y * P.n;
    for (var e = wid.x * WG + li; e < total; e += nwg.x * WG) {
        let i = cp.x * P.n + e;
        y[i] = fma(x[i] - mean, scale, bias);
    }
}

@compute @workgroup_size(WG)
fn gate(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let total = P.count * P.n;
    for (var i = gid.x; i < total; i += nwg.x * WG) {
        let o = i / P.n;
        let p = i % P.n;
        let g = table[o];
        let v = x[g.y * P.n + p];
        var r: f32;
        if g.x == 0u {
            r = P.c0 * max(v, 0.0);
        } else if g.x == 1u {
            r = P.c1 * tanh(v);
        } else {
            r = v * (P.c2 / (1.0 + exp(-x[g.z * P.n + p])));
        }
        y[i] = r;
    }
}

// Head r: bit r of P.count set = mean of unit vectors, clear = norm-max.
@compute @workgroup_size(WG)
fn heads_partial(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let r = wid.y;
    let mean_unit = ((P.count >> r) & 1u) != 0u;
    let per = (P.n + P.nch - 1u) / P.nch;
    let lo = min(wid.x * per, P.n);
    let hi = min(lo + per, P.n);
    var best = -1.0;
    var best_i = 0xffffffffu;
    var acc = vec3<f32>(0.0);
    for (var p = lo + li; p < hi; p += WG) {
        let v = vec3<f32>(x[(3u * r) * P.n + p], x[(3u * r + 1u) * P.n + p], x[(3u * r + 2u) * P.n + p]);
        let s = v.x * v.x + v.y * v.y + v.z * v.z;
        if mean_unit {
            acc += v / max(sqrt(s), P.eps);
        } else if s > best {
            // Ascending p per invocation: the first maximum wins, as on the CPU.
            best = s;
            best_i = p;
        }
    }
    red[li] = best;
    red_i[li] = best_i;
    red3[li] = acc;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s >>= 1u) {
        if li < s {
            let ov = red[li + s];
            let oi = red_i[li + s];
            if ov > red[li] || (ov == red[li] && oi < red_i[li]) {
                red[li] = ov;
                red_i[li] = oi;
            }
            red3[li] += red3[li + s];
        }
        workgroupBarrier();
    }
    if li == 0u {
        let o = 4u * (r * P.nch + wid.x);
        if mean_unit {
            y[o] = red3[0].x;
            y[o + 1u] = red3[0].y;
            y[o + 2u] = red3[0].z;
        } else {
            y[o] = red[0];
            y[o + 1u] = bitcast<f32>(red_i[0]);
        }
    }
}

@compute @workgroup_size(4)
fn heads_final(@builtin(local_invocation_index) r: u32) {
    if r >= 3u {
        return;
    }
    let mean_unit = ((P.count >> r) & 1u) != 0u;
    if mean_unit {
        var acc = vec3<f32>(0.0);
        for (var k = 0u; k < P.nch; k++) {
            let o = 4u * (r * P.nch + k);
            acc += vec3<f32>(partial[o], partial[o + 1u], partial[o + 2u]);
        }
        acc /= f32(P.n);
        y[3u * r] = acc.x;
        y[3u * r + 1u] = acc.y;
        y[3u * r + 2u] = acc.z;
    } else {
        var best = -1.0;
        var best_i = 0u;
        for (var k = 0u; k < P.nch; k++) {
            let o = 4u * (r * P.nch + k);
            let i = bitcast<u32>(partial[o + 1u]);
            // Chunks are in ascending voxel order: strict > keeps the first maximum.
            if partial[o] > best && i != 0xffffffffu {
                best = partial[o];
                best_i = i;
            }
        }
        for (var k = 0u; k < 3u; k++) {
            y[3u * r + k] = x[(3u * r + k) * P.n + best_i];
        }
    }
}
