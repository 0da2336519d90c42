// Multi-head attention with an online softmax (flash-style): the Nq x Nk score matrix is never
// stored. Each invocation owns TQ queries of one head and streams the keys in tiles of TK,
// rescaling its running output whenever the running maximum grows. Queries, accumulators and
// the key tile live in separate variables (`// unroll` blocks, see src/gpu/shader.rs): each K or
// V load then serves TQ queries.
//
//   O[q, h] = sum_j softmax_j(scale * Q[q, h] . K[j, h]) V[j, h]
//
// Q, K and V are read through texture mirrors (much faster than storage loads on lavapipe; see
// src/gpu/tensor.rs). They are separate bindings with their own row strides and offsets (in vec4), so the same
// kernel reads self-attention from one packed QKV buffer and cross-attention from two.
//
// With SHARED (llvmpipe with subgroups; TK is the subgroup size) lane l of a subgroup fetches
// key (and value) j0 + l of each tile and subgroupBroadcast hands every key to every lane: one
// fetch per key and channel group per subgroup instead of one per lane. All invocations of a
// workgroup stream the same keys of one head, so none may leave early: those past the queries
// compute clamped copies and store nothing.
//
// With STAGED (GPUs) Q, K and V are storage buffers instead (no buffer-to-texture copies)
// and the workgroup, whose queries all belong to one head, loads KV_TILE keys and values of that
// head into workgroup memory once per tile, each element by one invocation, for all of its
// WG * TQ queries to read from there; the stream over the keys is otherwise the same.

struct Params {
    nq: u32,
    nk: u32,
    heads: u32,
    scale: f32,
    q_stride: u32,
    q_offset: u32,
    k_stride: u32,
    k_offset: u32,
    v_stride: u32,
    v_offset: u32,
    o_stride: u32,
    o_offset: u32,
    q_batch: u32,
    kv_batch: u32,
    o_batch: u32,
    _pad: u32,
}

const TQ: u32 = 4u; // spec
const TK: u32 = 8u; // spec
const HD4: u32 = 8u; // spec
const WG: u32 = 64u; // spec
const STAGED: bool = false; // spec
const KV_TILE: u32 = 32u; // spec
const SHARED: bool = false; // spec
// 1: the keys fill whole tiles of TK, so no tile has keys past the end to mask (compiled in on
// llvmpipe, `Tuning::compiled_flags`, whose masked selects cost even where nothing is masked).
const WHOLE_KEY_TILES: u32 = 0u; // spec

// Finite stand-in for -inf: exp(NEG_BIG - m) is exactly 0 and never produces inf - inf.
const NEG_BIG: f32 = -3.0e38;

const MIRROR_MASK: u32 = host;
const MIRROR_SHIFT: u32 = host;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(4) var<storage, read_write> o_out: array<vec4<f32>>;

// if !STAGED
// mirror 1 q_in texel_q
// mirror 2 k_in texel_k
// mirror 3 v_in texel_v

fn load_q(i: u32) -> vec4<f32> {
    return texel_q(i);
}

// Channels d of key (value) j, whose rows start at `base`.
fn load_k(base: u32, j: u32, d: u32) -> vec4<f32> {
    return texel_k(base + j * p.k_stride + d);
}

fn load_v(base: u32, j: u32, d: u32) -> vec4<f32> {
    return texel_v(base + j * p.v_stride + d);
}
// end if

// if STAGED
@group(0) @binding(1) var<storage, read> q_in: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> k_in: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> v_in: array<vec4<f32>>;

var<workgroup> k_tile: array<vec4<f32>, KV_TILE * HD4>;
var<workgroup> v_tile: array<vec4<f32>, KV_TILE * HD4>;

fn load_q(i: u32) -> vec4<f32> {
    return q_in[i];
}

// From the tile holding key j (keys past the end were staged as copies of the last one).
fn load_k(base: u32, j: u32, d: u32) -> vec4<f32> {
    return k_tile[(j % KV_TILE) * HD4 + d];
}

fn load_v(base: u32, j: u32, d: u32) -> vec4<f32> {
    return v_tile[(j % KV_TILE) * HD4 + d];
}

// Keys and values tile0 .. tile0 + KV_TILE of this head into workgroup memory.
fn stage_tile(k_base: u32, v_base: u32, tile0: u32, lid: u32) {
    for (var t = lid; t < KV_TILE * HD4; t += WG) {
        let j = min(tile0 + t / HD4, p.nk - 1u);
        let d = t % HD4;
        k_tile[t] = k_in[k_base + j * p.k_stride + d];
        v_tile[t] = v_in[v_base + j * p.v_stride + d];
    }
}
// end if

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(global_invocation_id) gid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    // if SHARED
    @builtin(subgroup_invocation_id) lane: u32,
    // end if
) {
    let q0 = gid.x * TQ;
    // The staged kernel's invocations past the queries still help load the tiles.
    // if !STAGED
    // if !SHARED
    if (q0 >= p.nq) {
        return;
    }
    // end if
    // end if
    let h = gid.y;
    let bz = gid.z;
    // unroll t < TQ
    let qbase{t} = p.q_offset + bz * p.q_batch + min(q0 + {t}u, p.nq - 1u) * p.q_stride + h * HD4;
    // unroll d < HD4
    let q{t}_{d} = load_q(qbase{t} + {d}u) * p.scale;
    var acc{t}_{d} = vec4<f32>(0.0);
    // end unroll
    var m{t} = NEG_BIG;
    var l{t} = 0.0;
    // end unroll
    let k_base = p.k_offset + bz * p.kv_batch + h * HD4;
    let v_base = p.v_offset + bz * p.kv_batch + h * HD4;
    for (var j0 = 0u; j0 < p.nk; j0 += TK) {
        // if STAGED
        if (j0 % KV_TILE == 0u) {
            workgroupBarrier();
            stage_tile(k_base, v_base, j0, lid);
            workgroupBarrier();
        }
        // end if
        // if SHARED
        let js = min(j0 + lane, p.nk - 1u);
        // unroll d < HD4
        let ks{d} = load_k(k_base, js, {d}u);
        let vs{d} = load_v(v_base, js, {d}u);
        // end unroll
        // end if
        // unroll jj < TK
        let j{jj} = min(j0 + {jj}u, p.nk - 1u);
        let ok{jj} = (WHOLE_KEY_TILES == 1u) | (j0 + {jj}u < p.nk);
        // unroll d < HD4
        // if !SHARED
        let k{jj}_{d} = load_k(k_base, j{jj}, {d}u);
        // else
        let k{jj}_{d} = subgroupBroadcast(ks{d}, {jj}u);
        // end if
        // end unroll
        // end unroll
        // Query-major: each query vec4 is loaded once for all TK keys.
        // unroll t < TQ
        // unroll jj < TK
        var dp{t}_{jj} = 0.0;
        // end unroll
        // unroll d < HD4
        // unroll jj < TK
        dp{t}_{jj} += dot(q{t}_{d}, k{jj}_{d});
        // end unroll
        // end unroll
        // unroll jj < TK
        let s{t}_{jj} = select(NEG_BIG, dp{t}_{jj}, ok{jj});
        // end unroll
        // end unroll
        // unroll t < TQ
        var mx{t} = m{t};
        // unroll jj < TK
        mx{t} = max(mx{t}, s{t}_{jj});
        // end unroll
        let corr{t} = exp(m{t} - mx{t});
        m{t} = mx{t};
        l{t} = l{t} * corr{t};
        // unroll jj < TK
        let e{t}_{jj} = select(0.0, exp(s{t}_{jj} - mx{t}), ok{jj});
        l{t} = l{t} + e{t}_{jj};
        // end unroll
        // end unroll
        // unroll jj < TK
        // unroll d < HD4
        // if !SHARED
        let v{jj}_{d} = load_v(v_base, j{jj}, {d}u);
        // else
        let v{jj}_{d} = subgroupBroadcast(vs{d}, {jj}u);
        // end if
        // end unroll
        // end unroll
        // Accumulator-major: each accumulator is rescaled and takes all TK keys while it sits in
        // a register, instead of one spill round trip per key.
        // unroll t < TQ
        // unroll d < HD4
        var pv{t}_{d} = acc{t}_{d} * corr{t};
        // unroll jj < TK
        pv{t}_{d} += e{t}_{jj} * v{jj}_{d};
        // end unroll
        acc{t}_{d} = pv{t}_{d};
        // end unroll
        // end unroll
    }
    // unroll t < TQ
    if (q0 + {t}u < p.nq) {
        let inv{t} = 1.0 / l{t};
        let obase{t} = p.o_offset + bz * p.o_batch + (q0 + {t}u) * p.o_stride + h * HD4;
        // unroll d < HD4
        o_out[obase{t} + {d}u] = acc{t}_{d} * inv{t};
        // end unroll
    }
    // end unroll
}
