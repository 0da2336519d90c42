// The half of the GEMMs that matmul_tex.wgsl and matmul_staged.wgsl share (each kernel's source
// is its own file followed by this one): the uniform, the B mirror, the epilogue's bindings and
// the epilogue itself (bias, addend, ReLU or GELU, the store, the row partials).

struct Params {
    m: u32,
    n: u32,
    k: u32,
    flags: u32,       // FLAG_BIAS, FLAG_RELU, FLAG_GELU, FLAG_ADDEND (R), FLAG_VEC4_ROWS (rows of whole vec4s), FLAG_DISCARD (row partials only)
    a_stride: u32,    // A row stride, in vec4
    a_offset: u32,    // A start, in vec4
    c_stride: u32,    // C row stride, in floats
    c_offset: u32,    // C start, in floats
    batch: u32,       // independent problems along grid z
    a_batch: u32,     // A stride between problems, in vec4
    b_batch: u32,     // B stride between problems, in vec4
    c_batch: u32,     // C stride between problems, in floats
    r_batch: u32,     // R stride between problems, in floats
    b_stride: u32,   // B row stride, in vec4 (ceil(N / 4), or more)
    partial_stride: u32, // with ROW_PARTIALS: partials per row (grid width in invocations)
    k1_start: u32,    // with A_PARTS = 3: K where A's second part starts
    k2_start: u32,    // with A_PARTS = 3: K where A's third part starts
    a1_stride: u32,   // with A_PARTS = 3: the second part's row stride, in vec4
    a2_stride: u32,   // with A_PARTS = 3: the third part's row stride, in vec4
    _pad: u32,
}

const C_TEXTURE: bool = false; // spec

// Where part q of a split A (A_PARTS parts along K) starts and ends, in vec4 of K, and how its
// rows are laid out; with one part, A's view from the uniform. Only the first part has an
// offset and a batch stride (split products are single problems).
fn a_part_k4_start(q: u32) -> u32 {
    return select(select(p.k2_start, p.k1_start, q == 1u), 0u, q == 0u) / 4u;
}

fn a_part_k4_end(q: u32, k4: u32) -> u32 {
    return select(a_part_k4_start(q + 1u), k4, q + 1u == A_PARTS);
}

fn a_part_stride(q: u32) -> u32 {
    return select(select(p.a2_stride, p.a1_stride, q == 1u), p.a_stride, q == 0u);
}

fn a_part_base(q: u32, problem: u32) -> u32 {
    return select(0u, p.a_offset + problem * p.a_batch, q == 0u);
}

const FLAG_BIAS: u32 = host;
const FLAG_RELU: u32 = host;
const FLAG_GELU: u32 = host;
const FLAG_ADDEND: u32 = host;
const FLAG_VEC4_ROWS: u32 = host;
const FLAG_DISCARD: u32 = host;

const MIRROR_MASK: u32 = host;
const MIRROR_SHIFT: u32 = host;

@group(0) @binding(0) var<uniform> p: Params;
// mirror 2 b_tex texel_b
@group(0) @binding(3) var<storage, read> bias: array<f32>;
// C and R are float arrays viewed as vec4s: a vec4 store is one per-lane loop on lavapipe where
// four scalar stores are four. Unaligned outputs index single components.
@group(0) @binding(4) var<storage, read> addend: array<vec4<f32>>;
// With C_TEXTURE (llvmpipe's Winograd products) C exists only as its texture mirror, which
// the next kernel reads; its rows are whole vec4s (the host checks), stored as texels.
// if !C_TEXTURE
@group(0) @binding(5) var<storage, read_write> c: array<vec4<f32>>;

fn store_c(i: u32, value: vec4<f32>) {
    c[i] = value;
}
// else
// mirror_store 5 c_tex store_c
// end if

// With ROW_PARTIALS (whose bindings exist only then), each
// invocation also dots its finished outputs of every row with `head_weight` (one weight per
// column of C) and stores the sum: partials[row, gid.x] for problem gid.z. A following N -> 1
// layer per column group then only has to add the partials of its columns (partial_sums.wgsl)
// instead of reading C back.
// if ROW_PARTIALS
@group(0) @binding(6) var<storage, read> head_weight: array<f32>;
@group(0) @binding(7) var<storage, read_write> partials: array<f32>;

fn head_weight4(col4: u32) -> vec4<f32> {
    let col = col4 * 4u;
    let last = p.n - 1u;
    let w = vec4<f32>(head_weight[min(col, last)], head_weight[min(col + 1u, last)],
                      head_weight[min(col + 2u, last)], head_weight[min(col + 3u, last)]);
    return select(vec4<f32>(0.0), w, vec4<u32>(col, col + 1u, col + 2u, col + 3u) < vec4<u32>(p.n));
}
// end if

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
    if (flag(FLAG_GELU)) {
        return vec4<f32>(gelu(r.x), gelu(r.y), gelu(r.z), gelu(r.w));
    }
    if (flag(FLAG_RELU)) {
        return max(r, vec4<f32>(0.0));
    }
    return r;
}

// The four outputs at (row, columns 4 * col4 ..), finished as one vector: each tile element
// inlines the activation once, which keeps the unrolled shader small (SwiftShader, the browsers'
// fallback adapter, compiled the TM=16 variant with row partials in 6.8 s with an activation per
// column, 4.8 s with one per vector). Stored whole when rows are whole vec4s, else column by
// column below N; not stored at all with FLAG_DISCARD (a layer whose only reader is the
// following N -> 1 layer, fused as row partials). Returns the finished vector for the row partials: zero for a row past M or a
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
    let vec4_rows = flag(FLAG_VEC4_ROWS);
    if (flag(FLAG_ADDEND)) {
        if (vec4_rows) {
            r = r + addend[ra >> 2u];
        } else {
            let last = p.n - 1u - col;
            r = r + vec4<f32>(addend_at(ra), addend_at(ra + min(1u, last)),
                              addend_at(ra + min(2u, last)), addend_at(ra + min(3u, last)));
        }
    }
    r = activated4(r);
    if (flag(FLAG_DISCARD)) {
        return r;
    }
    let ca = p.c_offset + z * p.c_batch + at;
    // A texture C always has whole-vec4 rows (the host refuses others): never left unstored.
    if (vec4_rows || C_TEXTURE) {
        store_c(ca >> 2u, r);
        return r;
    }
    // if !C_TEXTURE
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
    // end if
    return r;
}

fn addend_at(i: u32) -> f32 {
    return addend[i >> 2u][i & 3u];
}

fn bias4(col4: u32) -> vec4<f32> {
    var b = vec4<f32>(0.0);
    if (flag(FLAG_BIAS)) {
        let col = col4 * 4u;
        let last = p.n - 1u;
        b = vec4<f32>(bias[min(col, last)], bias[min(col + 1u, last)], bias[min(col + 2u, last)],
                      bias[min(col + 3u, last)]);
    }
    return b;
}

