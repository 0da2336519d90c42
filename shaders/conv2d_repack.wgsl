// A convolution weight from its place in a parameter page, in PyTorch's [out_c, in_c, k, k]
// order, to the layout the convolution kernels read, [k, k, in_cp, out_cp] with both channel
// counts rounded up to 4 and the padding zero (conv2d.wgsl). Training keeps parameters,
// gradients and Adam's moments in PyTorch's order, so checkpoints are plain copies, and
// repacks each weight once per step, after the optimiser has moved it.
//
// With FLAG_FLIP the output is the weight of the stride-1 convolution that computes the
// data gradient: rows are output channels and columns input channels, taps mirrored,
// [k, k, out_cp, in_cp] with w'[ky, kx, co, ci] = w[co, ci, k - 1 - ky, k - 1 - kx].

struct Params {
    out_c: u32,
    in_c: u32,
    k: u32,
    offset: u32,
    rows: u32,   // in_cp, or out_cp with FLAG_FLIP
    cols: u32,   // out_cp, or in_cp with FLAG_FLIP
    total: u32,  // k * k * rows * cols
    flags: u32,
}

const WG: u32 = 64u; // spec

const FLAG_FLIP: u32 = host;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> page: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let o = (wid.x + wid.y * nwg.x) * WG + lid;
    if (o >= p.total) {
        return;
    }
    let col = o % p.cols;
    let row = (o / p.cols) % p.rows;
    let tap = o / (p.cols * p.rows);
    var ky = tap / p.k;
    var kx = tap % p.k;
    var co = col;
    var ci = row;
    if (flag(FLAG_FLIP)) {
        co = row;
        ci = col;
        ky = p.k - 1u - ky;
        kx = p.k - 1u - kx;
    }
    var v = 0.0;
    if (co < p.out_c && ci < p.in_c) {
        v = page[p.offset + ((co * p.in_c + ci) * p.k + ky) * p.k + kx];
    }
    out[o] = v;
}
