// Multi-head attention with an online softmax (flash-style): the Nq x Nk score matrix is never
// stored. Each invocation owns TQ queries of one head and streams the keys in tiles of TK,
// rescaling its running output whenever the running maximum grows.
//
//   O[q, h] = sum_j softmax_j(scale * Q[q, h] . K[j, h]) V[j, h]
//
// Q, K and V are separate bindings with their own row strides and offsets (in vec4), so the same
// kernel reads self-attention from one packed QKV buffer and cross-attention from two.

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

// Finite stand-in for -inf: exp(NEG_BIG - m) is exactly 0 and never produces inf - inf.
const NEG_BIG: f32 = -3.0e38;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> q_in: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> k_in: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> v_in: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> o_out: array<vec4<f32>>;

@compute @workgroup_size(WG, 1, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let q0 = gid.x * TQ;
    if (q0 >= p.nq) {
        return;
    }
    let h = gid.y;
    let bz = gid.z;
    var q: array<vec4<f32>, TQ * HD4>;
    for (var t = 0u; t < TQ; t++) {
        let row = min(q0 + t, p.nq - 1u);
        let base = p.q_offset + bz * p.q_batch + row * p.q_stride + h * HD4;
        for (var d = 0u; d < HD4; d++) {
            q[t * HD4 + d] = q_in[base + d] * p.scale;
        }
    }
    var m: array<f32, TQ>;
    var l: array<f32, TQ>;
    var acc: array<vec4<f32>, TQ * HD4>;
    for (var t = 0u; t < TQ; t++) {
        m[t] = NEG_BIG;
    }
    let k_base = p.k_offset + bz * p.kv_batch + h * HD4;
    let v_base = p.v_offset + bz * p.kv_batch + h * HD4;
    for (var j0 = 0u; j0 < p.nk; j0 += TK) {
        var s: array<f32, TQ * TK>;
        for (var jj = 0u; jj < TK; jj++) {
            let j = min(j0 + jj, p.nk - 1u);
            var kv: array<vec4<f32>, HD4>;
            for (var d = 0u; d < HD4; d++) {
                kv[d] = k_in[k_base + j * p.k_stride + d];
            }
            let valid = j0 + jj < p.nk;
            for (var t = 0u; t < TQ; t++) {
                var dp = vec4<f32>(0.0);
                for (var d = 0u; d < HD4; d++) {
                    dp += q[t * HD4 + d] * kv[d];
                }
                s[t * TK + jj] = select(NEG_BIG, (dp.x + dp.y) + (dp.z + dp.w), valid);
            }
        }
        for (var t = 0u; t < TQ; t++) {
            var mx = m[t];
            for (var jj = 0u; jj < TK; jj++) {
                mx = max(mx, s[t * TK + jj]);
            }
            let corr = exp(m[t] - mx);
            m[t] = mx;
            var sum = l[t] * corr;
            for (var d = 0u; d < HD4; d++) {
                acc[t * HD4 + d] *= corr;
            }
            for (var jj = 0u; jj < TK; jj++) {
                let e = select(0.0, exp(s[t * TK + jj] - mx), j0 + jj < p.nk);
                s[t * TK + jj] = e;
                sum += e;
            }
            l[t] = sum;
        }
        for (var jj = 0u; jj < TK; jj++) {
            let j = min(j0 + jj, p.nk - 1u);
            var vv: array<vec4<f32>, HD4>;
            for (var d = 0u; d < HD4; d++) {
                vv[d] = v_in[v_base + j * p.v_stride + d];
            }
            for (var t = 0u; t < TQ; t++) {
                let e = s[t * TK + jj];
                for (var d = 0u; d < HD4; d++) {
                    acc[t * HD4 + d] += e * vv[d];
                }
            }
        }
    }
    for (var t = 0u; t < TQ; t++) {
        let row = q0 + t;
        if (row >= p.nq) {
            break;
        }
        let inv = 1.0 / l[t];
        let base = p.o_offset + bz * p.o_batch + row * p.o_stride + h * HD4;
        for (var d = 0u; d < HD4; d++) {
            o_out[base + d] = acc[t * HD4 + d] * inv;
        }
    }
}
