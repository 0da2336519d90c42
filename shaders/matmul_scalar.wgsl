// The same products as matmul.wgsl for any K (no vec4 alignment), register-blocked TM x TN.
// Used where K % 4 != 0; the model itself never needs it (its channels are padded to vec4).

struct Params {
    m: u32,
    n: u32,
    k: u32,
    flags: u32,       // FLAG_BIAS, FLAG_RELU, FLAG_ADDEND (R)
    a_stride: u32,    // in floats
    a_offset: u32,
    c_stride: u32,
    c_offset: u32,
    batch: u32,
    a_batch: u32,
    b_batch: u32,
    c_batch: u32,
    r_batch: u32,
    b_stride: u32,    // B row stride for [K, N] layouts, in floats (N, or more when padded)
    _pad1: u32,
    _pad2: u32,
    _pad3: u32,
    _pad4: u32,
    _pad5: u32,
    _pad6: u32,
}

const TM: u32 = 4u; // spec
const TN: u32 = 4u; // spec
const WG_X: u32 = 8u; // spec
const WG_Y: u32 = 8u; // spec
const B_TRANSPOSED: bool = true; // spec

const FLAG_BIAS: u32 = host;
const FLAG_RELU: u32 = host;
const FLAG_ADDEND: u32 = host;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read> addend: array<f32>;
@group(0) @binding(5) var<storage, read_write> c: array<f32>;

@compute @workgroup_size(WG_X, WG_Y, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let row0 = gid.y * TM;
    let col0 = gid.x * TN;
    if (row0 >= p.m || col0 >= p.n) {
        return;
    }
    let a0 = p.a_offset + gid.z * p.a_batch;
    let b0 = gid.z * p.b_batch;
    var acc: array<f32, TM * TN>;
    for (var kk = 0u; kk < p.k; kk++) {
        var w: array<f32, TN>;
        for (var j = 0u; j < TN; j++) {
            let col = min(col0 + j, p.n - 1u);
            if (B_TRANSPOSED) {
                w[j] = b[b0 + col * p.k + kk];
            } else {
                w[j] = b[b0 + kk * p.b_stride + col];
            }
        }
        for (var i = 0u; i < TM; i++) {
            let x = a[a0 + min(row0 + i, p.m - 1u) * p.a_stride + kk];
            for (var j = 0u; j < TN; j++) {
                acc[i * TN + j] += x * w[j];
            }
        }
    }
    let c0 = p.c_offset + gid.z * p.c_batch;
    for (var i = 0u; i < TM; i++) {
        let row = row0 + i;
        if (row >= p.m) {
            break;
        }
        for (var j = 0u; j < TN; j++) {
            let col = col0 + j;
            if (col < p.n) {
                var v = acc[i * TN + j];
                if (flag(FLAG_BIAS)) {
                    v = v + bias[col];
                }
                if (flag(FLAG_ADDEND)) {
                    v = v + addend[gid.z * p.r_batch + row * p.c_stride + col];
                }
                if (flag(FLAG_RELU)) {
                    v = max(v, 0.0);
                }
                c[c0 + row * p.c_stride + col] = v;
            }
        }
    }
}
