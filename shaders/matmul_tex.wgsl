// C = A·B with both operands read through texture mirrors (see src/gpu/tensor.rs: vec4 i of a
// tensor is texel (i % MIRROR_WIDTH, i / MIRROR_WIDTH)):
//
//   C[m, n] = sum_k A[m, k] * B[k, n]  (+ bias[n]) (+ R[m, n]) (ReLU)      -- B is [K, N]
//
// R is an optional addend with C's row stride (per problem: r_batch, 0 to share one). A may be a
// strided view and C a strided view of a wider buffer. K must be a multiple of 4 and B's rows
// are whole vec4s (zero-padded past N when N is not a multiple of 4); the scalar kernel covers
// the rest.
//
// Each invocation owns TM rows by TN4 vec4 columns of C, held in separate variables (the
// `// unroll` blocks of src/gpu/shader.rs): an indexed accumulator array would live in scratch
// memory on lavapipe. Per group of 4 k, it fetches TM texels of A and 4 * TN4 of B for
// 4 * TM * TN4 vec4 multiply-adds.

struct Params {
    m: u32,
    n: u32,
    k: u32,
    flags: u32,       // FLAG_BIAS, FLAG_RELU, FLAG_GELU, FLAG_ADDEND (R), FLAG_VEC4_ROWS (rows of whole vec4s)
    a_stride: u32,    // A row stride, in vec4
    a_offset: u32,    // A start, in vec4
    c_stride: u32,    // C row stride, in floats
    c_offset: u32,    // C start, in floats
    batch: u32,       // independent problems along grid z
    a_batch: u32,     // A stride between problems, in vec4
    b_batch: u32,     // B stride between problems, in vec4
    c_batch: u32,     // C stride between problems, in floats
    r_batch: u32,     // R stride between problems, in floats
    b_stride4: u32,   // B row stride, in vec4 (ceil(N / 4), or more)
    partial_stride: u32, // with ROW_PARTIALS: partials per row (grid width in invocations)
    _pad: u32,
}

const TM: u32 = 16u; // spec
const TN4: u32 = 2u; // spec
const WG_X: u32 = 8u; // spec
const WG_Y: u32 = 4u; // spec
const ROW_PARTIALS: u32 = 0u; // spec

const FLAG_BIAS: u32 = host;
const FLAG_RELU: u32 = host;
const FLAG_GELU: u32 = host;
const FLAG_ADDEND: u32 = host;
const FLAG_VEC4_ROWS: u32 = host;

const MIRROR_MASK: u32 = host;
const MIRROR_SHIFT: u32 = host;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var a_tex: texture_2d<f32>;
@group(0) @binding(2) var b_tex: texture_2d<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
// C and R are float arrays viewed as vec4s: a vec4 store is one per-lane loop on lavapipe where
// four scalar stores are four. Unaligned outputs index single components.
@group(0) @binding(4) var<storage, read> addend: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> c: array<vec4<f32>>;

// With ROW_PARTIALS = 1 (an `// unroll` of one, so the bindings exist only then), each
// invocation also dots its finished outputs of every row with `head_weight` (one weight per
// column of C) and stores the sum: partials[row, gid.x] for problem gid.z. A following N -> 1
// layer per column group then only has to add the partials of its columns (partial_sums.wgsl)
// instead of reading C back.
// unroll q < ROW_PARTIALS
@group(0) @binding(6) var<storage, read> head_weight: array<f32>;
@group(0) @binding(7) var<storage, read_write> partials: array<f32>;

fn head_weight4(col4: u32) -> vec4<f32> {
    let col = col4 * 4u;
    let last = p.n - 1u;
    let w = vec4<f32>(head_weight[min(col, last)], head_weight[min(col + 1u, last)],
                      head_weight[min(col + 2u, last)], head_weight[min(col + 3u, last)]);
    return select(vec4<f32>(0.0), w, vec4<u32>(col, col + 1u, col + 2u, col + 3u) < vec4<u32>(p.n));
}
// end unroll

// erfc(z) for z >= 0 by the Chebyshev fit of Numerical Recipes (`erfcc`): relative error below
// 1.2e-7 everywhere, so the exact-erf GELU keeps its precision for large negative inputs, where
// 1 + erf(x) cancels.
fn erfc_pos(z: f32) -> f32 {
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -1.26551223 + t * (1.00002368 + t * (0.37409196 + t * (0.09678418 + t * (-0.18628806
        + t * (0.27886807 + t * (-1.13520398 + t * (1.48851587 + t * (-0.82215223 + t * 0.17087277))))))));
    return t * exp(-z * z + poly);
}

// PyTorch's default (exact) GELU, x * (1 + erf(x / sqrt 2)) / 2, through erfc on each side.
fn gelu(x: f32) -> f32 {
    let e = 0.5 * erfc_pos(abs(x) * 0.70710678118654752);
    return select(x * (1.0 - e), x * e, x < 0.0);
}

fn activated4(r: vec4<f32>) -> vec4<f32> {
    if ((p.flags & FLAG_GELU) != 0u) {
        return vec4<f32>(gelu(r.x), gelu(r.y), gelu(r.z), gelu(r.w));
    }
    if ((p.flags & FLAG_RELU) != 0u) {
        return max(r, vec4<f32>(0.0));
    }
    return r;
}

fn texel_a(i: u32) -> vec4<f32> {
    return textureLoad(a_tex, vec2<u32>(i & MIRROR_MASK, i >> MIRROR_SHIFT), 0);
}

fn texel_b(i: u32) -> vec4<f32> {
    return textureLoad(b_tex, vec2<u32>(i & MIRROR_MASK, i >> MIRROR_SHIFT), 0);
}

// The four outputs at (row, columns 4 * col4 ..), finished as one vector: each tile element
// inlines the activation once, which keeps the unrolled shader small (SwiftShader, the browsers'
// fallback adapter, compiled the TM=16 variant with row partials in 6.8 s with an activation per
// column, 4.8 s with one per vector). Stored whole when rows are whole vec4s, else column by
// column below N. Returns the finished vector for the row partials: zero for a row past M or a
// vec4 wholly past N; lanes past N in the last vec4 hold the clamped bias's value, which the
// partials' zero weights cancel.
fn put4(v: vec4<f32>, b: vec4<f32>, row: u32, col4: u32, z: u32) -> vec4<f32> {
    let col = col4 * 4u;
    if ((row >= p.m) | (col >= p.n)) {
        return vec4<f32>(0.0);
    }
    let at = row * p.c_stride + col;
    var r = v + b;
    let ra = z * p.r_batch + at;
    let vec4_rows = (p.flags & FLAG_VEC4_ROWS) != 0u;
    if ((p.flags & FLAG_ADDEND) != 0u) {
        if (vec4_rows) {
            r = r + addend[ra >> 2u];
        } else {
            let last = p.n - 1u - col;
            r = r + vec4<f32>(addend_at(ra), addend_at(ra + min(1u, last)),
                              addend_at(ra + min(2u, last)), addend_at(ra + min(3u, last)));
        }
    }
    r = activated4(r);
    let ca = p.c_offset + z * p.c_batch + at;
    if (vec4_rows) {
        c[ca >> 2u] = r;
        return r;
    }
    c[ca >> 2u][ca & 3u] = r.x;
    if (col + 1u < p.n) {
        c[(ca + 1u) >> 2u][(ca + 1u) & 3u] = r.y;
    }
    if (col + 2u < p.n) {
        c[(ca + 2u) >> 2u][(ca + 2u) & 3u] = r.z;
    }
    if (col + 3u < p.n) {
        c[(ca + 3u) >> 2u][(ca + 3u) & 3u] = r.w;
    }
    return r;
}

fn addend_at(i: u32) -> f32 {
    return addend[i >> 2u][i & 3u];
}

fn bias4(col4: u32) -> vec4<f32> {
    var b = vec4<f32>(0.0);
    if ((p.flags & FLAG_BIAS) != 0u) {
        let col = col4 * 4u;
        let last = p.n - 1u;
        b = vec4<f32>(bias[min(col, last)], bias[min(col + 1u, last)], bias[min(col + 2u, last)],
                      bias[min(col + 3u, last)]);
    }
    return b;
}

@compute @workgroup_size(WG_X, WG_Y, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let row0 = gid.y * TM;
    let col40 = gid.x * TN4;
    let k4 = p.k / 4u;
    let n4 = (p.n + 3u) / 4u;
    let bs = p.b_stride4;
    if (row0 >= p.m || col40 >= n4) {
        return;
    }
    let a0 = p.a_offset + gid.z * p.a_batch;
    let b0 = gid.z * p.b_batch;
    // unroll i < TM
    let a_row{i} = a0 + min(row0 + {i}u, p.m - 1u) * p.a_stride;
    // unroll j < TN4
    var acc{i}_{j} = vec4<f32>(0.0);
    // end unroll
    // end unroll
    // unroll j < TN4
    let b_col{j} = b0 + min(col40 + {j}u, n4 - 1u);
    // end unroll
    for (var kk = 0u; kk < k4; kk++) {
        let b_row = kk * 4u * bs;
        // unroll j < TN4
        let w0_{j} = texel_b(b_row + b_col{j});
        let w1_{j} = texel_b(b_row + bs + b_col{j});
        let w2_{j} = texel_b(b_row + 2u * bs + b_col{j});
        let w3_{j} = texel_b(b_row + 3u * bs + b_col{j});
        // end unroll
        // unroll i < TM
        let x{i} = texel_a(a_row{i} + kk);
        // unroll j < TN4
        acc{i}_{j} += x{i}.x * w0_{j};
        acc{i}_{j} += x{i}.y * w1_{j};
        acc{i}_{j} += x{i}.z * w2_{j};
        acc{i}_{j} += x{i}.w * w3_{j};
        // end unroll
        // end unroll
    }
    // unroll j < TN4
    let bias{j} = bias4(col40 + {j}u);
    // end unroll
    // unroll i < TM
    // unroll j < TN4
    let out{i}_{j} = put4(acc{i}_{j}, bias{j}, row0 + {i}u, col40 + {j}u, gid.z);
    // end unroll
    // end unroll
    // unroll q < ROW_PARTIALS
    // unroll j < TN4
    let hw{j} = head_weight4(col40 + {j}u);
    // end unroll
    // unroll i < TM
    var part{i} = 0.0;
    // unroll j < TN4
    part{i} += dot(out{i}_{j}, hw{j});
    // end unroll
    if (row0 + {i}u < p.m) {
        partials[(gid.z * p.m + row0 + {i}u) * p.partial_stride + gid.x] = part{i};
    }
    // end unroll
    // end unroll
}
