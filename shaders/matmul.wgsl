// Register-blocked C = A·Wᵀ over storage buffers, with vec4 loads along K:
//
//   linear:    C[m, n] = sum_k A[m, k] * W[n, k]  (+ bias[n]) (+ R[m, n]) (ReLU)   -- W is [N, K]
// R is an optional addend with C's row stride (per problem: r_batch, 0 to share one). The model
// stores its weights as [K, N] and runs matmul_tex.wgsl, which is much faster on lavapipe; this
// kernel serves operands that only exist in PyTorch's layout.
//
// Each invocation owns a TM x TN block of C. K must be a multiple of 4; matmul_scalar.wgsl
// covers any K. Rows and columns past M and N are clamped on load and skipped
// on store, so any M and N work. A and C may be strided views (row stride and offset), which lets
// one GEMM read a column slice of another's output or write into a slice of a wider buffer.

struct Params {
    m: u32,
    n: u32,
    k: u32,
    flags: u32,       // FLAG_BIAS, FLAG_RELU, FLAG_ADDEND (R)
    a_stride: u32,    // A row stride, in vec4
    a_offset: u32,    // A start, in vec4
    c_stride: u32,    // C row stride, in floats
    c_offset: u32,    // C start, in floats
    batch: u32,       // independent problems along grid z
    a_batch: u32,     // A stride between problems, in vec4
    b_batch: u32,     // B stride between problems, in vec4
    c_batch: u32,     // C stride between problems, in floats
    r_batch: u32,     // R stride between problems, in floats
    _pad0: u32,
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

const TN4: u32 = TN / 4u;

const FLAG_BIAS: u32 = host;
const FLAG_RELU: u32 = host;
const FLAG_ADDEND: u32 = host;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> b: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read> addend: array<f32>;
@group(0) @binding(5) var<storage, read_write> c: array<f32>;

fn epilogue(v: f32, row: u32, col: u32, z: u32) -> f32 {
    var r = v;
    if (flag(FLAG_BIAS)) {
        r = r + bias[col];
    }
    if (flag(FLAG_ADDEND)) {
        r = r + addend[z * p.r_batch + row * p.c_stride + col];
    }
    if (flag(FLAG_RELU)) {
        r = max(r, 0.0);
    }
    return r;
}

@compute @workgroup_size(WG_X, WG_Y, 1)
fn linear(@builtin(global_invocation_id) gid: vec3<u32>) {
    let row0 = gid.y * TM;
    let col0 = gid.x * TN;
    if (row0 >= p.m || col0 >= p.n) {
        return;
    }
    let k4 = p.k / 4u;
    let a0 = p.a_offset + gid.z * p.a_batch;
    let b0 = gid.z * p.b_batch;
    var a_row: array<u32, TM>;
    for (var i = 0u; i < TM; i++) {
        a_row[i] = a0 + min(row0 + i, p.m - 1u) * p.a_stride;
    }
    var w_row: array<u32, TN>;
    for (var j = 0u; j < TN; j++) {
        w_row[j] = b0 + min(col0 + j, p.n - 1u) * k4;
    }
    var acc: array<vec4<f32>, TM * TN>;
    for (var kk = 0u; kk < k4; kk++) {
        var w: array<vec4<f32>, TN>;
        for (var j = 0u; j < TN; j++) {
            w[j] = b[w_row[j] + kk];
        }
        for (var i = 0u; i < TM; i++) {
            let x = a[a_row[i] + kk];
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
                let s = acc[i * TN + j];
                c[c0 + row * p.c_stride + col] = epilogue((s.x + s.y) + (s.z + s.w), row, col, gid.z);
            }
        }
    }
}
