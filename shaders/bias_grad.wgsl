// A Linear layer's bias gradient, db = the column sums of dY: c[n] (+)= sum over rows
// [m_start, m_start + m) of a[row, n], for a = dY (row stride lda), into float c_offset of c (a
// gradient page). One workgroup per column: its invocations walk every WG-th row from their
// own, and the workgroup adds their sums in a fixed tree, so the sum's order never depends on
// scheduling. (One invocation per column left a 256-wide layer four workgroups with 8192-row
// walks.) FLAG_ACCUMULATE adds to what c holds; llvmpipe ends a loop statement after 65535
// iterations in all, so a long M is several dispatches, each adding to the last.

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

var<workgroup> partial: array<f32, WG>;

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    // Columns past n (the grid's last row) sum nothing and store nothing, but pass every
    // barrier with the others.
    let col = wid.x + wid.y * nwg.x;
    let live = col < p.n;
    var sum = 0.0;
    if (live) {
        for (var m = p.m_start + lid; m < p.m_start + p.m; m = m + WG) {
            sum = sum + a[m * p.lda + col];
        }
    }
    partial[lid] = sum;
    workgroupBarrier();
    for (var half = WG / 2u; half > 0u; half = half / 2u) {
        if (lid < half) {
            partial[lid] = partial[lid] + partial[lid + half];
        }
        workgroupBarrier();
    }
    if (live && lid == 0u) {
        let at = p.c_offset + col;
        if (flag(FLAG_ACCUMULATE)) {
            c[at] = c[at] + partial[0];
        } else {
            c[at] = partial[0];
        }
    }
}
