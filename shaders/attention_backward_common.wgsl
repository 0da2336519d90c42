// Shared by the three passes of attention's backward (attention_backward_{stats,dq,dkdv}.wgsl).
// Softmax attention per head, O = softmax(scale * Q Kᵀ) V, differentiated flash-style: the
// Nq x Nk probabilities are never stored; each pass recomputes the scores it needs from Q and K
// and the row's log-sum-exp:
//   stats: lse_i = log sum_j exp(s_ij),  D_i = dO_i . O_i,          s_ij = scale * Q_i . K_j
//   dq:    dQ_i = scale * sum_j P_ij (dO_i . V_j - D_i) K_j,         P_ij = exp(s_ij - lse_i)
//   dkdv:  dV_j = sum_i P_ij dO_i,   dK_j = scale * sum_i P_ij (dO_i . V_j - D_i) Q_i
// Each workgroup owns WG * RB queries (dq, stats) or keys (dkdv) of one head, and streams the
// other side through workgroup memory WG rows at a time.
// Every tensor is a view: element (batch b, row r, head h, channel c) of X lives at vec4
// x.offset + b * x.batch + r * x.row + h * HD4 + c / 4, so packed QKV buffers and per-batch
// key sets are read where the forward wrote them. One invocation owns RB queries (dq, stats)
// or RB keys (dkdv), so that each streamed row it fetches serves RB of its own, and keeps
// their rows in registers, as separate variables
// (`// unroll`): llvmpipe counts every iteration of a loop statement against a limit of 65535
// per invocation, so a per-channel loop inside the stream over 8192 keys would be cut short.

struct View {
    offset: u32,
    row: u32,
    batch: u32,
    _pad: u32,
}

struct Params {
    nq: u32,
    nk: u32,
    heads: u32,
    scale: f32,
    q: View,
    k: View,
    v: View,
    o: View,
    d_o: View,
    d_q: View,
    d_k: View,
    d_v: View,
}

const HD4: u32 = 8u; // spec
const WG: u32 = 32u; // spec
// Keys (queries) a step of the inner loop takes, unrolled: llvmpipe pays for every loop
// iteration. From a workgroup tile WG is a multiple of it; with SHARED it is the subgroup's
// size, each lane fetching one of the step's rows and subgroup broadcasts handing it to the
// others (llvmpipe: a workgroup-memory read at an address every lane shares is still a
// gather there).
const TK: u32 = 8u; // spec
const SHARED: bool = false; // spec
// Rows each invocation owns.
const RB: u32 = 1u; // spec
// The streamed side fills whole steps of TK rows, so no step masks rows past the end
// (compiled in on llvmpipe, whose masked selects cost even where nothing is masked).
const WHOLE: bool = false; // spec

// Finite stand-in for -inf: exp(NEG_BIG - m) is exactly 0 and never produces inf - inf.
const NEG_BIG: f32 = -3.0e38;

fn at(x: View, b: u32, r: u32, h: u32) -> u32 {
    return x.offset + b * x.batch + r * x.row + h * HD4;
}

fn stat_index(b: u32, h: u32, i: u32) -> u32 {
    return (b * p.heads + h) * p.nq + i;
}
