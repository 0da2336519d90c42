// A Linear layer's bias gradient, db = the column sums of dY: c[n] (+)= sum over rows
// [m_start, m_start + m) of a[row, n], for a = dY (row stride lda), into float c_offset of c (a
// gradient page). One invocation per column, walking the rows in order (neighbouring
// invocations read neighbouring floats). FLAG_ACCUMULATE adds to what c holds; llvmpipe ends a
// loop statement after 65535 iterations in all, so a long M is several dispatches, each adding
// to the last.

struct Params {
    m: u32,
    n: u32,
    lda: u32,
    c_offset: u32,
    flags: u32,
    m_start: u32,
    _pad0: u32,
    _pad1: u32,
}

const WG: u32 = 64u; // spec

const FLAG_ACCUMULATE: u32 = host;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read_write> c: array<f32>;

@compute @workgroup_size(WG, 1, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let col = gid.x;
    if (col >= p.n) {
        return;
    }
    var sum = 0.0;
    for (var m = p.m_start; m < p.m_start + p.m; m = m + 1u) {
        sum = sum + a[m * p.lda + col];
    }
    let at = p.c_offset + col;
    if (flag(FLAG_ACCUMULATE)) {
        c[at] = c[at] + sum;
    } else {
        c[at] = sum;
    }
}
