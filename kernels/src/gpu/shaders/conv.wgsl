// kernels / GPU backend: direct 3D convolution with "same" zero padding,
// for the U-Net convs and the E3CNN's equivariant convs alike.
//
// The host prepends the tile constants (K, TX, TY, TZ, VZ, TCO, CI_CHUNK) so
// every shared array has a compile-time size. One workgroup computes TCO
// output channels on a TX x TY x TZ block of voxels; each invocation keeps
// 4 channels x VZ consecutive z voxels in registers (vec4 per voxel). Input
// channels are visited in chunks: their halo'd block and the matching weights
// are staged in workgroup memory once and reused by every invocation.
// Each channel tile visits only the input channels whose kernel slice is not
// all zero (the parity selection rules zero whole blocks of an equivariant
// kernel), listed per tile by the host.

struct Params {
    dx: u32,
    dy: u32,
    dz: u32,
    tiles_y: u32,
    tiles_z: u32,
    // Offsets into `tables`: per-tile (start, count) pairs, input channel list, output channel map.
    meta_tiles: u32,
    meta_cis: u32,
    meta_comap: u32,
    // Offset (in vec4) of the per-tile biases in `w`.
    bias_offset: u32,
    elu: u32,
    alpha: f32,
    _pad: u32,
}

const PAD: u32 = (K - 1u) / 2u;
const HX: u32 = TX + K - 1u;
const HY: u32 = TY + K - 1u;
const HZ: u32 = TZ + K - 1u;
const HALO: u32 = HX * HY * HZ;
const KKK: u32 = K * K * K;
const CG: u32 = TCO / 4u;
const ZG: u32 = TZ / VZ;
const NVG: u32 = TX * TY * ZG;
const WG: u32 = NVG * CG;
const RZ: u32 = VZ + K - 1u;
const NO_CHANNEL: u32 = 0xffffffffu;

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;
@group(0) @binding(3) var<storage, read> w: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> tables: array<u32>;

var<workgroup> s_x: array<f32, CI_CHUNK * HALO>;
var<workgroup> s_w: array<vec4<f32>, CI_CHUNK * KKK * CG>;
var<workgroup> s_count: u32;

@compute @workgroup_size(WG)
fn conv3d(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let tile = wid.y;
    let tz0 = (wid.x % P.tiles_z) * TZ;
    let rest = wid.x / P.tiles_z;
    let ty0 = (rest % P.tiles_y) * TY;
    let tx0 = (rest / P.tiles_y) * TX;
    // Voxel groups vary fastest, so a subgroup shares one channel group's weights.
    let vg = li % NVG;
    let cg = li / NVG;
    let lz = (vg % ZG) * VZ;
    let ly = (vg / ZG) % TY;
    let lx = vg / (ZG * TY);
    let start = tables[P.meta_tiles + 2u * tile];
    if li == 0u {
        s_count = tables[P.meta_tiles + 2u * tile + 1u];
    }
    // The count is per workgroup; this makes it provably uniform for the barriers.
    let count = workgroupUniformLoad(&s_count);
    let n = P.dx * P.dy * P.dz;
    var acc: array<vec4<f32>, VZ>;
    for (var c0 = 0u; c0 < count; c0 += CI_CHUNK) {
        for (var i = li; i < CI_CHUNK * HALO; i += WG) {
            let cc = i / HALO;
            let h = i % HALO;
            let hz = h % HZ;
            let hy = (h / HZ) % HY;
            let hx = h / (HZ * HY);
            let gx = i32(tx0 + hx) - i32(PAD);
            let gy = i32(ty0 + hy) - i32(PAD);
            let gz = i32(tz0 + hz) - i32(PAD);
            var v = 0.0;
            if gx >= 0 && gx < i32(P.dx) && gy >= 0 && gy < i32(P.dy) && gz >= 0 && gz < i32(P.dz) {
                let ci = tables[P.meta_cis + start + c0 + cc];
                v = x[ci * n + (u32(gx) * P.dy + u32(gy)) * P.dz + u32(gz)];
            }
            s_x[i] = v;
        }
        let wbase = (start + c0) * KKK * CG;
        for (var i = li; i < CI_CHUNK * KKK * CG; i += WG) {
            s_w[i] = w[wbase + i];
        }
        workgroupBarrier();
        for (var cc = 0u; cc < CI_CHUNK; cc++) {
            for (var kx = 0u; kx < K; kx++) {
                for (var ky = 0u; ky < K; ky++) {
                    let hb = cc * HALO + ((lx + kx) * HY + ly + ky) * HZ + lz;
                    var row: array<f32, RZ>;
                    for (var r = 0u; r < RZ; r++) {
                        row[r] = s_x[hb + r];
                    }
                    let wb = (cc * KKK + (kx * K + ky) * K) * CG + cg;
                    for (var kz = 0u; kz < K; kz++) {
                        let wv = s_w[wb + kz * CG];
                        for (var v = 0u; v < VZ; v++) {
                            acc[v] = fma(wv, vec4<f32>(row[v + kz]), acc[v]);
                        }
                    }
                }
            }
        }
        workgroupBarrier();
    }
    let ox = tx0 + lx;
    let oy = ty0 + ly;
    if ox >= P.dx || oy >= P.dy {
        return;
    }
    let b = w[P.bias_offset + tile * CG + cg];
    for (var v = 0u; v < VZ; v++) {
        let oz = tz0 + lz + v;
        if oz < P.dz {
            var r = acc[v] + b;
            if P.elu != 0u {
                r = select(P.alpha * (exp(r) - vec4<f32>(1.0)), r, r > vec4<f32>(0.0));
            }
            for (var j = 0u; j < 4u; j++) {
                let co = tables[P.meta_comap + tile * TCO + cg * 4u + j];
                if co != NO_CHANNEL {
                    y[co * n + (ox * P.dy + oy) * P.dz + oz] = r[j];
                }
            }
        }
    }
}
